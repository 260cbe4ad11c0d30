"""End-to-end time and worst frame of the shipped motions at standard resolution: `iavca repose`
on a preset for each motion (walking, running, arm_raise, deep_squat), XDMF series and quality
report written; per motion the seconds per frame and the worst frame on every quality target,
by default (every frame finished: the first by the finishing pass, each next one from the
frame before's correction where that meets the targets) and with `--fast` (skinning, repair,
needle lift).

    .venv/bin/python bench/bench_motion.py [--preset male_average] [--resolution standard]
        [--motions walking running arm_raise deep_squat] [--frames N] [--modes default fast]
        [--workers N] [--repeat N]

A frame's seconds vary by ~30 % between runs on a 2-core machine: ``--repeat N`` runs each
motion and mode N times (a row each) and ends with the spread of the medians and end-to-end
times.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from iavca.cli import main as iavca_main
from iavca.repositioning.targets import quality_targets
from iavca.skeleton.motion import read_motion

POSES = Path(__file__).resolve().parents[1] / "skeletons" / "poses"
#: (record field, heading, worst of the frames: max or min, format)
FIGURES = (
    ("n_inverted", "inv", max, "{:d}"),
    ("share_sj_below_threshold", "SJ<0.2 %", max, "{:.2%}"),
    ("soft_nodes_inside_bone", "in bone", max, "{:d}"),
    ("soft_volume_change", "vol %", None, "{:+.2%}"),
    ("min_altitude_mm", "alt mm", min, "{:.3f}"),
    ("min_dihedral_deg", "dih deg", min, "{:.2f}"),
    ("skin_nodes_inside_body", "skin in", max, "{:d}"),
    ("skin_faces_crossing", "skin x", max, "{:d}"),
)


def run(preset: str, resolution: str, motion: str, frames: int | None, fast: bool, workers: int) -> dict:
    """One `iavca repose` of ``motion``; its records, end-to-end seconds and exit status."""
    path = POSES / f"{motion}.mot"
    extra = []
    if frames:
        span = float(read_motion(path).times_s[-1])
        extra = ["--rate", f"{(frames - 1) / span * (1 + 1e-9):.9g}"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "motion"
        start = time.perf_counter()
        code = iavca_main(
            [
                "-q",
                "repose",
                f"preset:{preset}",
                "--resolution",
                resolution,
                "--motion",
                str(path),
                *extra,
                "-o",
                str(out),
                "--workers",
                str(workers),
                *(["--fast"] if fast else []),
            ]
        )
        total = time.perf_counter() - start
        records = json.loads((out / "quality.json").read_text())["records"]
    return {"records": records, "total_s": total, "code": code}


def met(record: dict, bounds: dict) -> bool:
    """Whether one frame's record meets every quality target (targets.toml)."""
    fields = {
        "inverted": record["n_inverted"],
        "share_sj_below_0_2": record["share_sj_below_threshold"],
        "soft_nodes_inside_bone": record["soft_nodes_inside_bone"],
        "soft_volume_change": record["soft_volume_change"],
        "min_altitude_mm": record["min_altitude_mm"],
        "skin_nodes_inside_body": record["skin_nodes_inside_body"],
        "skin_faces_crossing": record["skin_faces_crossing"],
    }
    return all(t.met(fields[t.field]) for t in bounds if t.field in fields)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="male_average")
    ap.add_argument("--resolution", default="standard")
    ap.add_argument("--motions", nargs="+", default=["walking", "running", "arm_raise", "deep_squat"])
    ap.add_argument("--frames", type=int, default=None, help="resample each motion to this many frames")
    ap.add_argument("--modes", nargs="+", default=["default", "fast"], choices=["default", "fast"])
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1, as iavca repose)")
    ap.add_argument(
        "--repeat", type=int, default=1, help="run each motion and mode this many times (a row each): seconds vary"
    )
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    bounds = quality_targets()
    head = ["motion", "mode", "frames", "s/frame median", "max", "end to end s", "full/carried/none"]
    head += [h for _, h, _, _ in FIGURES] + ["frames meeting every target"]
    print(f"{args.preset} ({args.resolution}), {args.workers} worker process(es)")
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    spread = {}
    for motion in args.motions:
        for mode in args.modes:
            for _ in range(args.repeat):
                got = run(args.preset, args.resolution, motion, args.frames, mode == "fast", args.workers)
                spread.setdefault((motion, mode), []).append(_row(got, motion, mode, bounds))
    if args.repeat > 1:
        for (motion, mode), runs in spread.items():
            medians, totals = [m for m, _ in runs], [t for _, t in runs]
            print(
                f"{motion} {mode}: s/frame median {min(medians):.2f}-{max(medians):.2f}, "
                f"end to end {min(totals):.1f}-{max(totals):.1f} s over {len(runs)} runs"
            )


def _row(got: dict, motion: str, mode: str, bounds) -> tuple[float, float]:
    """Print one run's table row; (its median seconds a frame, its end-to-end seconds)."""
    records = got["records"]
    seconds = [r["seconds"] for r in records]
    how = [sum(r["finishing"] == h for r in records) for h in ("full", "carried", "none")]
    cells = [motion, mode, str(len(records)), f"{statistics.median(seconds):.2f}", f"{max(seconds):.2f}"]
    cells += [f"{got['total_s']:.1f}", "/".join(map(str, how))]
    for field, _, worst, form in FIGURES:
        values = [r[field] for r in records]
        value = max(values, key=abs) if worst is None else worst(values)
        cells.append(form.format(value))
    cells.append(f"{sum(met(r, bounds) for r in records)} of {len(records)}")
    print("| " + " | ".join(cells) + " |", flush=True)
    return statistics.median(seconds), got["total_s"]


if __name__ == "__main__":
    main()
