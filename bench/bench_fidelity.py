"""Kinematic fidelity of the six public OpenSim model families driving an avatar: through
``--osim`` (the user's model itself) and through the template + coordinate map.

For each model: every free rotational coordinate swept over its full range (``--steps`` values,
the others at the registered rest pose), then a composed walk / squat / arm raise
(:mod:`iavca.skeleton.sweeps`). Per frame, each body both models have: the angle between the
avatar segment's rotation relative to its parent (fitted to the deformed mesh's bone nodes)
and the user body's (OpenSim forward kinematics; both as changes from the registered rest
pose), and the joint-centre distance after registration. The template column feeds the same
frames through the coordinate map (if the family needs one) and the template's ranges
(clamping counted) and compares, per body, the template's and the user's model's changes of
the rotation relative to the parent from the registered reference (mapped the same way), each
in its parent's body frame: what remains is the map's signs and offsets, the ranges, and the
kinematic structures (a coupled knee, the lumbar spine over five levels).

    .venv/bin/python bench/bench_fidelity.py [--resolution small] [--steps 7] [--models DIR]
"""

from __future__ import annotations

import argparse
import logging
import lzma
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from iavca.avatars.make import make
from iavca.repositioning.fidelity import measure
from iavca.repositioning.pipeline import prepare
from iavca.skeleton.model import Skeleton, resolve_motion
from iavca.skeleton.motion import Motion, apply_map, load_map
from iavca.skeleton.sweeps import composed_motion, coordinate_sweeps

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "osim"
#: model -> the coordinate map its motions need on the template path (None: same names and signs)
MODELS = {n: r["coordinate_map"] or None for n, r in tomllib.loads((DATA / "families.toml").read_text()).items()}


def model_files(where: Path) -> dict[str, Path]:
    """The six models, decompressed from tests/data/osim into ``where``."""
    out = {}
    for name in MODELS:
        out[name] = where / f"{name}.osim"
        out[name].write_bytes(lzma.decompress((DATA / f"{name}.osim.xz").read_bytes()))
    return out


def frames_of(user: Skeleton, reference: dict, steps: int, n_composed: int) -> list[tuple[str, dict]]:
    """(what the frame sweeps, every coordinate's value SI) for the sweeps and the composed motion."""
    out = []
    for name, value in coordinate_sweeps(user, steps):
        v = {n: x for n, x in reference.items() if not user.coordinates[n].dependent}
        v[name] = value
        out.append((name, dict(user.resolve(v, degrees=False, warn=False).values)))
    _, composed = composed_motion(user, n_composed)
    for k in range(n_composed):
        v = {n: composed[n][k] for n in composed}
        out.append(("composed", dict(user.resolve(v, degrees=False, warn=False).values)))
    return out


def template_values(rep, user: Skeleton, frames: list[tuple[str, dict]], map_name: str | None):
    """The frames as the template path sees them: written in degrees, the map applied, resolved
    against the template's ranges (clamping logged once)."""
    names = [n for n in user.coordinates if not user.coordinates[n].dependent]
    values = np.array([[user.info(n).from_si(v[n]) for n in names] for _, v in frames])
    motion = Motion(np.arange(len(frames)) * 0.01, tuple(names), values, True, "sweeps")
    if map_name:
        motion = apply_map(motion, load_map(map_name))
    return resolve_motion(rep.skeleton, motion)


def _change(ref, now, child: str, parent: str) -> np.ndarray:
    """How ``child`` turned relative to ``parent`` from pose ``ref`` to ``now`` (both
    :class:`~iavca.skeleton.model.BodyPoses`), in the parent's body frame."""

    def rot(poses, name):
        return np.eye(3) if name == "ground" else poses.rotations[poses.bodies.index(name)]

    return rot(now, parent).T @ rot(now, child) @ (rot(ref, parent).T @ rot(ref, child)).T


def _template_body(segment: str | None) -> str:
    return "ground" if segment is None else segment


def angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(r).magnitude()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", default="small")
    parser.add_argument("--preset", default="female_small")
    parser.add_argument("--steps", type=int, default=7)
    parser.add_argument("--composed", type=int, default=40, help="frames of the composed motion")
    parser.add_argument("--only", help="one model (file stem)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        rep = prepare(make(preset=args.preset, resolution=args.resolution), tmp / "fit")
        print(f"avatar {args.preset} at {args.resolution}: fitted in {time.perf_counter() - t0:.1f} s")
        files = model_files(tmp)
        summary, per_coordinate = [], []
        for name, map_name in MODELS.items():
            if args.only and name != args.only:
                continue
            t1 = time.perf_counter()
            driven = rep.driven_by(files[name])
            user, drv = driven.skeleton, driven.driver
            frames = frames_of(user, driven.rest_values, args.steps, args.composed)
            reference = dict(user.resolve(driven.rest_values, degrees=False, warn=False).values)
            # the template at the registered reference: its changes are measured from there
            ref_t, *tmpl = template_values(rep, user, [("reference", reference), *frames], map_name)
            user_ref = user.forward_kinematics(reference)
            tmpl_ref = rep.skeleton.forward_kinematics(ref_t.values)
            osim_deg = {p.body: 0.0 for p in drv.pairs}
            tmpl_deg = {p.body: 0.0 for p in drv.pairs}
            centre_mm = {p.body: 0.0 for p in drv.pairs}
            by_coord: dict[str, list[float]] = {}
            clamped: dict[str, int] = {}
            for (what, values), resolved in zip(frames, tmpl, strict=True):
                pose = drv.drive(values)
                nodes = rep.deformer.deform(pose.transforms)  # bone nodes: the gate never moves them
                fid = measure(driven.bone_fits, drv, pose, nodes)
                user_now = user.forward_kinematics(values)
                tmpl_now = rep.skeleton.forward_kinematics(resolved.values)
                worst_t = 0.0
                for p in drv.pairs:
                    osim_deg[p.body] = max(osim_deg[p.body], fid.body_deg[p.body])
                    template = _change(tmpl_ref, tmpl_now, p.child, _template_body(p.parent))
                    err = angle_deg(_change(user_ref, user_now, p.body, p.parent_body).T @ template)
                    tmpl_deg[p.body] = max(tmpl_deg[p.body], err)
                    worst_t = max(worst_t, err)
                    centre_mm[p.body] = max(centre_mm[p.body], fid.body_centre_mm[p.body])
                for c in resolved.clamped:
                    clamped[c.name] = clamped.get(c.name, 0) + 1
                by_coord.setdefault(what, []).append(worst_t)
            seconds = time.perf_counter() - t1
            summary.append(
                (name, drv.body_map.name, map_name or "-", osim_deg, tmpl_deg, centre_mm, clamped, len(frames), seconds)
            )
            per_coordinate.append((name, {c: max(v) for c, v in by_coord.items()}))
        print()
        print(
            "| model | body map | coordinate map | frames | worst --osim deg (body) | worst template deg (body) "
            "| worst joint-centre mm (body) | frames clamped on the template | s |"
        )
        print("| --- | --- | --- | ---: | ---: | ---: | ---: | --- | ---: |")
        for name, bmap, cmap, o, t, c, clamped, n, s in summary:
            ob, tb, cb = max(o, key=o.get), max(t, key=t.get), max(c, key=c.get)
            cl = ", ".join(f"{k} {v}" for k, v in sorted(clamped.items(), key=lambda x: -x[1])[:6]) or "none"
            print(
                f"| {name} | {bmap} | {cmap} | {n} | {o[ob]:.1e} ({ob}) | {t[tb]:.2f} ({tb}) | {c[cb]:.1f} ({cb}) "
                f"| {cl} | {s:.1f} |"
            )
        print()
        print("Per body, worst over every frame (deg), --osim / template:")
        for name, _, _, o, t, *_ in summary:
            print(f"  {name}: " + ", ".join(f"{b} {o[b]:.0e}/{t[b]:.1f}" for b in o))
        print()
        print("Template path, worst body error in the sweep of each coordinate (deg):")
        for name, by in per_coordinate:
            print(f"  {name}: " + ", ".join(f"{c} {v:.1f}" for c, v in by.items()))


if __name__ == "__main__":
    main()
