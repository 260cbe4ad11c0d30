"""End-to-end time of a motion at standard resolution (the #7 target: 100 frames in <= 15 s):
`iavca repose` on a preset, the shipped walking cycle resampled to the number of frames asked
for, XDMF series and quality report written; prints the stage times and per-frame figures.

    .venv/bin/python bench/bench_motion.py [--preset male_average] [--frames 100] [--resolution standard]
        [--workers N] [--skin-contact]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from iavca.cli import main as iavca_main
from iavca.skeleton.motion import read_motion


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="male_average")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--resolution", default="standard")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1, as iavca repose)")
    ap.add_argument(
        "--skin-contact", action="store_true", help="as iavca repose --skin-contact (frames skip it by default)"
    )
    args = ap.parse_args()
    walking = Path(__file__).resolve().parents[1] / "skeletons" / "poses" / "walking.mot"
    span = float(read_motion(walking).times_s[-1])
    rate = (args.frames - 1) / span * (1 + 1e-9)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "motion"
        start = time.perf_counter()
        code = iavca_main(
            [
                "-q",
                "repose",
                f"preset:{args.preset}",
                "--resolution",
                args.resolution,
                "--motion",
                str(walking),
                "--rate",
                f"{rate:.9g}",
                "-o",
                str(out),
                "--workers",
                str(args.workers),
                *(["--skin-contact"] if args.skin_contact else []),
            ]
        )
        total = time.perf_counter() - start
        records = json.loads((out / "quality.json").read_text())["records"]
        size_mb = sum(p.stat().st_size for p in out.iterdir()) / 1e6
    seconds = [r["seconds"] for r in records]
    print(
        f"{args.preset} ({args.resolution}), walking resampled to "
        f"{len(records)} frames at {rate:.1f} Hz; exit status {code}"
    )
    workers = args.workers
    print(
        f"end to end {total:.1f} s (target 15 s for 100 frames) on {workers} "
        f"worker process(es); frames {sum(seconds):.1f} s of compute "
        f"(summed over the workers): first {seconds[0]:.2f} s, median "
        f"{statistics.median(seconds):.2f} s, max {max(seconds):.2f} s"
    )
    print(
        f"inverted after the gate: max {max(r['n_inverted'] for r in records)} "
        f"(before: {min(r['inverted_before_repair'] for r in records)}-"
        f"{max(r['inverted_before_repair'] for r in records)}); SJ < 0.2: "
        f"{100 * max(r['share_sj_below_threshold'] for r in records):.2f} % at most; "
        f"soft nodes in bone: max {max(r['soft_nodes_inside_bone'] for r in records)}; "
        f"skin moved by the repair: max {max(r['skin_repair_mm'] for r in records):.1f} mm; "
        f"smallest altitude {min(r['min_altitude_mm'] for r in records):.3f} mm, dihedral "
        f"{min(r['min_dihedral_deg'] for r in records):.2f} deg, time step "
        f"{min(r['time_step_us'] for r in records):.3f} us; skin nodes inside the body: max "
        f"{max(r['skin_nodes_inside_body'] for r in records)}, skin triangle pairs crossing: max "
        f"{max(r['skin_faces_crossing'] for r in records)}; skin contact "
        f"{sum(r['step_seconds'].get('skin', 0.0) for r in records):.1f} s in all"
    )
    print(f"outputs {size_mb:.0f} MB")


if __name__ == "__main__":
    main()
