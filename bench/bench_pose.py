"""Seconds per single pose at standard resolution, split by the quality gate's steps (the
target: every pose <= 10 s with every target met): each preset is prepared once, then posed
into each named pose with the finishing pass, as `iavca repose --pose` does. Prints per pose
the steps' seconds, the peak resident memory while it ran and every target's figure.

    .venv/bin/python bench/bench_pose.py [--presets male_average ...] [--poses squatting ...] [--resolution standard]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import iavca.avatars
from iavca.repositioning.pipeline import pose_frames, prepare
from iavca.skeleton.poses import named_poses

STEPS = ("deform", "repair", "relax", "optimize", "volume", "smooth", "skin", "needles", "assess")


class PeakMemory:
    """The largest resident set size (MB) of this process while it is entered, sampled from
    /proc every 20 ms (the kernel's own peak, ru_maxrss, never resets)."""

    def __enter__(self) -> PeakMemory:
        self.peak_mb, self._stop = self._rss_mb(), threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak_mb = max(self.peak_mb, self._rss_mb())

    @staticmethod
    def _rss_mb() -> float:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    presets = ["male_average", "male_tall_heavy", "female_small", "female_muscular"]
    ap.add_argument("--presets", nargs="+", default=presets)
    ap.add_argument("--poses", nargs="+", default=sorted(named_poses()))
    ap.add_argument("--resolution", default="standard")
    args = ap.parse_args()
    figures = ["peak MB", "inverted", "SJ<0.2 %", "in bone", "soft vol %", "alt mm", "dih deg", "skin in", "skin x"]
    header = ["avatar", "pose", "s", *STEPS, *figures]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    worst = 0.0
    for preset in args.presets:
        avatar = iavca.avatars.make(preset=preset, resolution=args.resolution)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            rep = prepare(avatar, tmp, finishing="relaxation")  # every pose times only its own work
            print(f"| {preset} | (prepare) | {time.perf_counter() - start:.1f} |" + " |" * (len(header) - 3))
            for pose in args.poses:
                values = pose_frames(rep.skeleton, pose)[1][0].values
                with PeakMemory() as memory:
                    r = rep.pose(values, pose, improve=True)
                q, steps = r.quality, r.step_seconds
                worst = max(worst, r.seconds)
                cells = [
                    preset,
                    pose,
                    f"{r.seconds:.1f}",
                    *(f"{steps[s]:.1f}" if s in steps else "-" for s in STEPS),
                    f"{memory.peak_mb:.0f}",
                    f"{q.n_inverted}",
                    f"{100 * q.share_sj_below_threshold:.2f}",
                    f"{q.soft_nodes_inside_bone}",
                    f"{100 * q.soft_volume_change:+.2f}",
                    f"{q.min_altitude_mm:.3f}",
                    f"{q.min_dihedral_deg:.2f}",
                    f"{q.skin_nodes_inside_body}",
                    f"{q.skin_faces_crossing}",
                ]
                print("| " + " | ".join(cells) + " |", flush=True)
    print(f"worst pose {worst:.1f} s (target 10 s)")


if __name__ == "__main__":
    main()
