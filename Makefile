# The two commands of the README: `make install`, then `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: install test bench demo clean

install: $(BIN)/iavca

$(BIN)/iavca: pyproject.toml docs/examples/iavca-example-deformer/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -m pip install --quiet -e docs/examples/iavca-example-deformer
	$(BIN)/python -m pip install --quiet --no-deps anny==0.6.2
	touch $@

test: install
	$(BIN)/python -m pytest -q

bench: install
	$(BIN)/python bench/bench_io.py
	$(BIN)/python bench/bench_figure9.py
	$(BIN)/python bench/bench_deformers.py
	$(BIN)/python bench/bench_skeleton.py
	$(BIN)/python bench/bench_avatars.py
	$(BIN)/python bench/bench_parts.py

# The report's case studies on the default avatar (male_average, standard resolution): the
# five named poses, with every output of `iavca repose` in demo/.
demo: install
	$(BIN)/iavca repose preset:male_average --pose standing --pose walking --pose running --pose sitting --pose squatting -o demo

clean:
	rm -rf $(VENV) build *.egg-info
