# The two commands of the README: `make install`, then `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: install test lint fuzz check-wheel bench demo clean

install: $(BIN)/iavca

$(BIN)/iavca: pyproject.toml docs/examples/iavca-example-deformer/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -m pip install --quiet -e docs/examples/iavca-example-deformer
	$(BIN)/python -m pip install --quiet --no-deps anny==0.6.2
	touch $@

test: lint
	$(BIN)/python -m pytest -q

# ruff (lint and format, configured in pyproject.toml) and the layer check: no import cycle
# between iavca's modules, no import of iavca/cli/ from the library (tests/test_layout.py).
lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q tests/test_layout.py

# More than 10,000 fuzzed decks, motions, batch plans and .osim models (tests/test_fuzz.py):
# each a success or a clean iavca error, never a crash, a hang or a file outside its folder.
fuzz: install
	IAVCA_FUZZ=full $(BIN)/python -m pytest -q -s tests/test_fuzz.py

# The standalone install: the wheel alone in a fresh virtual environment makes an avatar and
# reposes it (.ci/check-wheel; CI runs it after `make test`).
check-wheel:
	PYTHON=$(PYTHON) bash .ci/check-wheel

bench: install
	$(BIN)/python bench/bench_io.py
	$(BIN)/python bench/bench_figure9.py
	$(BIN)/python bench/bench_deformers.py
	$(BIN)/python bench/bench_skeleton.py
	$(BIN)/python bench/bench_fidelity.py
	$(BIN)/python bench/bench_avatars.py
	$(BIN)/python bench/bench_parts.py
	$(BIN)/python bench/bench_motion.py
	$(BIN)/python bench/bench_volume.py

# The report's case studies (Figure 11): the four preset avatars at standard resolution, each
# from standing to walking, running, sitting and squatting, on two dask workers; demo/ gets one
# directory per case (.vtu, .png, case.json), summary.csv, summary.png and contact_sheet.png;
# then male_average in the five poses of the shoulder and the deep folds, in demo/extreme_poses/.
demo: install
	$(BIN)/iavca batch docs/examples/demo_case_studies.toml -o demo --workers 2
	$(BIN)/iavca batch docs/examples/demo_extreme_poses.toml -o demo/extreme_poses --workers 2

clean:
	rm -rf $(VENV) build *.egg-info
