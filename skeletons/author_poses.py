"""Write the named poses and motions of skeletons/poses.toml as skeletons/poses/*.mot.

.venv/bin/python skeletons/author_poses.py
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from iavca.skeleton.model import Skeleton
from iavca.skeleton.motion import write_motion

HERE = Path(__file__).resolve().parent
FEET = ("calcn_r", "calcn_l", "toes_r", "toes_l")


def lowest_foot_m(skeleton: Skeleton, pose: dict) -> float:
    poses = skeleton.forward_kinematics(skeleton.resolve(pose).values)
    return float(min(poses.body(b)[1][1] for b in FEET))


def static_pose(skeleton: Skeleton, values: dict, ground: float) -> dict:
    pose = dict(values)
    pose["pelvis_ty"] = skeleton.coordinates["pelvis_ty"].default
    pose["pelvis_ty"] += ground - lowest_foot_m(skeleton, pose)
    return pose


def cycle(spec: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    n = int(spec["frames"])
    phase = np.linspace(0.0, 1.0, n, endpoint=False)
    knots = np.linspace(0.0, 1.0, 11)
    curves = {}

    def curve(values, shift=0.0):
        return CubicSpline(knots, np.asarray(values, float), bc_type="periodic")((phase + shift) % 1.0)

    for name, values in spec.get("right", {}).items():
        curves[f"{name}_r"] = curve(values)
        curves[f"{name}_l"] = curve(values, 0.5)
    for name, values in spec.get("whole", {}).items():
        curves[name] = curve(values)
    times = phase * float(spec["cycle_s"])
    if "speed_m_s" in spec:
        curves["pelvis_tx"] = float(spec["speed_m_s"]) * times
    return times, curves


def grounded(skeleton: Skeleton, curves: dict[str, np.ndarray], n: int, ground: float) -> None:
    """Set ``curves["pelvis_ty"]`` so that each of the ``n`` frames' lowest foot point is at ``ground``."""
    heights = []
    for k in range(n):
        frame = {name: float(np.broadcast_to(values, (n,))[k]) for name, values in curves.items()}
        heights.append(static_pose(skeleton, frame, ground)["pelvis_ty"])
    curves["pelvis_ty"] = np.array(heights)


def complete(skeleton: Skeleton, values: dict) -> tuple[list[str], dict]:
    """Every independent coordinate, with the template's default (user units) where not given."""
    names = skeleton.independent_coordinates
    full = {n: skeleton.coordinates[n].from_si(skeleton.coordinates[n].default) for n in names}
    full.update(values)
    return names, full


def main() -> None:
    with open(HERE / "poses.toml", "rb") as fh:
        spec = tomllib.load(fh)
    skeleton = Skeleton()
    ground = lowest_foot_m(skeleton, {})
    out = HERE / "poses"
    for name, pose in spec.items():
        if "static" in pose:
            columns, values = complete(skeleton, static_pose(skeleton, pose["static"], ground))
            write_motion(
                out / f"{name}.mot", [0.0], columns, np.array([[values[c] for c in columns]]), name=name, overwrite=True
            )
        else:
            times, curves = cycle(pose)
            if pose.get("grounded", False):
                grounded(skeleton, curves, len(times), ground)
            columns, values = complete(skeleton, curves)
            data = np.column_stack([np.broadcast_to(values[c], times.shape) for c in columns])
            write_motion(out / f"{name}.mot", times, columns, data, name=name, overwrite=True)
        print(f"wrote {out / name}.mot")


if __name__ == "__main__":
    main()
