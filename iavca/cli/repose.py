"""``iavca repose AVATAR (--pose NAME | --motion FILE.mot) -o OUTDIR``: the end-to-end pipeline.

Writes into OUTDIR: ``skeleton.osim`` (the template scaled to the avatar), per named pose
``<pose>.vtu`` (``--k``: also the LS-DYNA split deck ``<pose>/<pose>.k``), ``<pose>.png`` and
``<pose>.mot`` (the coordinate values actually applied, after maps and clamping, for the
OpenSim GUI); for a motion ``<motion>.xdmf`` + ``.h5`` (one topology, one float32 geometry per
frame) and ``<motion>.mot``; and ``quality.json`` with one record per pose or frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..repositioning.pipeline import DEFAULT_DEFORMER
from .help import epilog
from .tables import format_table

log = logging.getLogger(__name__)


def _row(name: str, fr) -> list[str]:
    q = fr.quality
    return [
        name,
        str(q.n_inverted),
        str(fr.inverted_before_repair),
        f"{100 * q.share_sj_below_threshold:.2f}",
        f"{q.scaled_jacobian_p1:.3f}",
        f"{q.min_dihedral_deg:.2f}",
        f"{q.min_altitude_mm:.3f}",
        f"{100 * q.soft_volume_change:+.2f}",
        f"{q.bone_rigidity_error_mm:.1e}",
        str(q.soft_nodes_inside_bone),
        "-" if q.skin_nodes_inside_body is None else str(q.skin_nodes_inside_body),
        "-" if q.skin_faces_crossing is None else str(q.skin_faces_crossing),
        f"{fr.skin_repair_mm:.1f}",
        f"{fr.bulge_mm:+.1f}",
        "-" if fr.fidelity is None else f"{fr.fidelity.worst_deg:.1e}",
        f"{fr.seconds:.2f}",
    ]


def _applied_mot(path: Path, skeleton, times, resolved) -> None:
    from ..skeleton.motion import write_motion

    names = list(skeleton.coordinates)
    values = np.array([[skeleton.info(n).from_si(r.values[n]) for n in names] for r in resolved])
    write_motion(path, times, names, values, in_degrees=True, name="iavca applied", overwrite=True)


def _frames(skeleton, args, *, user_model: bool = False):
    """[(name, times, resolved frames, is a motion)] for the motion and the named poses (with a
    user's model driving, ``--map`` named its body map: the motion is in its own coordinates)."""
    from ..repositioning.pipeline import motion_frames, named_poses_refused, pose_frames

    if user_model and args.pose:
        raise named_poses_refused("--pose", ", ".join(args.pose))
    out = []
    if args.motion:
        times, frames = motion_frames(
            skeleton,
            args.motion,
            map_name=None if user_model else args.map,
            start_s=args.start,
            end_s=args.end,
            stride=args.stride,
            rate_hz=args.rate,
            strict=args.strict_ranges,
        )
        out.append((Path(args.motion).stem, times, frames, True))
    for name in args.pose or []:
        out.append((name, *pose_frames(skeleton, name), False))
    if args.set:
        from ..repositioning.pipeline import set_frames

        out.append(("set", *set_frames(skeleton, parse_settings(args.set), strict=args.strict_ranges), False))
    return out


def parse_settings(items: list[str]) -> dict[str, float]:
    """``--set NAME=VALUE`` arguments as coordinate name -> value (degrees or metres)."""
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not sep or not name.strip() or not np.isfinite(value):
            raise InputError(
                "a coordinate value is malformed",
                field="--set",
                expected="NAME=VALUE, e.g. knee_angle_r=-90",
                actual=item,
            )
        out[name.strip()] = value
    return out


def cmd_repose(args: argparse.Namespace) -> int:
    from ..io.atomic import staged_directory

    if not args.pose and not args.motion and not args.set:
        raise InputError(
            "say what to repose to",
            field="--pose/--motion/--set",
            expected="a named pose, a .mot file or coordinate values",
            actual="none",
        )
    if args.set:
        parse_settings(args.set)  # malformed values fail now, not after the avatar is fitted
    start = time.perf_counter()
    workers = args.workers
    if workers < 1:
        raise InputError("bad worker count", field="--workers", expected="1 or more", actual=str(workers))
    if args.motion:  # a malformed motion fails now, not after the avatar is fitted
        from ..skeleton.checks import check_motion

        check_motion(args.motion)
    with staged_directory(Path(args.output), overwrite=args.overwrite) as out:
        return _repose(args, out, start)


def _repose(args: argparse.Namespace, out: Path, start: float) -> int:
    """:func:`cmd_repose` writing into ``out`` (the staging folder of the output)."""
    from rich.progress import Progress

    from ..avatars.load import load_avatar
    from ..io import write_model
    from ..io.atomic import write_text_atomic
    from ..io.xdmf_series import write_series
    from ..repositioning.pipeline import finishing_on, prepare, stream_positions

    workers = args.workers
    model = load_avatar(args.avatar, args.resolution)
    body_map = args.map if args.osim is not None else None  # ignored for iavca's own skeleton
    improve, skin_contact = finishing_on(args.improve, args.fast), finishing_on(args.skin_contact, args.fast)
    rep = prepare(model, out, deformer=args.deformer, osim=args.osim, body_map=body_map, finishing=improve)
    from ..skeleton.model import clamping

    records, rows, failed, clamped = [], [], [], {}
    for name, times, resolved, is_motion in _frames(rep.skeleton, args, user_model=rep.user_model):
        _applied_mot(out / f"{name}.mot", rep.skeleton, times, resolved)
        if summary := clamping(resolved):
            clamped[name] = {n: dataclasses.asdict(c) for n, c in summary.items()}
        results = []  # frame results without their node positions (a motion streams those to its XDMF)
        # refreshed by hand: no display thread runs while the frames' worker processes fork
        with Progress(disable=args.quiet or len(resolved) == 1, transient=True, auto_refresh=False) as bar:
            task = bar.add_task(f"{name}", total=len(resolved))
            labels = [name] if not is_motion else [f"{name}[{k}]" for k in range(len(resolved))]

            def advance():
                bar.advance(task)
                bar.refresh()

            frames = rep.poses(
                (r.values for r in resolved),
                labels,
                workers=workers if is_motion else 1,
                improve=improve,
                restore_volume=args.volume,
                skin_contact=skin_contact,
            )
            positions = stream_positions(frames, results, keep_positions=not is_motion, after=advance)
            if is_motion:
                write_series(out / f"{name}.xdmf", model.tets, model.labels, times, positions, overwrite=True)
            else:
                single = list(positions)
        for k, fr in enumerate(results):
            label = name if not is_motion else f"{name}[{k}] t={times[k]:.3f}"
            rows.append(_row(label, fr))
            records.append(
                {
                    "pose": name,
                    "frame": k,
                    "time_s": times[k],
                    "inverted_before_repair": fr.inverted_before_repair,
                    "seconds": fr.seconds,
                    "finishing": fr.finishing,
                    "fast": args.fast,
                    "skin_contact": skin_contact,
                    "step_seconds": dict(fr.step_seconds),
                    "skin_repair_mm": fr.skin_repair_mm,
                    "smoothed_nodes": fr.smoothed_nodes,
                    "volume_bulge_mm": fr.bulge_mm,
                    "volume_regions": [dataclasses.asdict(z) for z in fr.volume_zones],
                    **fr.quality.to_dict(),
                    **(fr.fidelity.to_dict() if fr.fidelity is not None else {}),
                }
            )
            if problem := _missed(fr.quality, rep.gate.settings):
                failed.append(f"{label} ({problem})")
        if not is_motion:
            posed = model.with_nodes(single[0])
            write_model(posed, out / f"{name}.vtu", overwrite=True)
            if args.k:  # with sections and materials (iavca.io.materials); --split: the report's layout
                target = out / name / f"{name}.k" if args.split else out / f"{name}.k"
                write_model(posed, target, overwrite=True, split=args.split)
            if not args.no_png:
                from ..avatars.views import render_avatar

                render_avatar(posed, out / f"{name}.png", title=name, overwrite=True)
    write_text_atomic(
        out / "quality.json",
        json.dumps(
            {
                "avatar": args.avatar,
                "deformer": args.deformer,
                "clamped": clamped,
                **_driver_record(rep),
                "records": records,
            },
            indent=1,
        ),
        overwrite=True,
    )
    if not args.quiet:
        print(format_table(rows))
        print(f"wrote {args.output} ({time.perf_counter() - start:.1f} s)")
    if failed:
        log.error(
            "%d poses/frames miss the gate's bounds (inverted elements, needles below the altitude "
            "or dihedral bound, or skin inside the body): %s",
            len(failed),
            ", ".join(failed[:10]),
        )
        if args.strict:
            return 2
    return 0


def _missed(q, settings) -> str:
    """What a frame's quality misses of the gate's hard bounds ('' when nothing): inverted
    elements, the smallest altitude and dihedral below the needle bounds, skin nodes inside the
    body and skin triangles crossing each other."""
    out = []
    if q.n_inverted:
        out.append(f"{q.n_inverted} inverted")
    if q.min_altitude_mm < settings.needle_altitude_mm:
        out.append(f"altitude {q.min_altitude_mm:.3f} < {settings.needle_altitude_mm:g} mm")
    if q.min_dihedral_deg < settings.needle_dihedral_deg:
        out.append(f"dihedral {q.min_dihedral_deg:.2f} < {settings.needle_dihedral_deg:g} deg")
    if q.skin_nodes_inside_body:
        out.append(f"{q.skin_nodes_inside_body} skin nodes inside the body")
    if q.skin_faces_crossing:
        out.append(f"{q.skin_faces_crossing} skin triangle pairs crossing")
    return ", ".join(out)


def _driver_record(rep) -> dict:
    """What drove the avatar, for quality.json: the template, or the user's model with its body
    map and registration."""
    if not rep.user_model:
        return {"driver": {"model": str(rep.osim_path.name), "kind": "template"}}
    d = rep.driver
    reg = d.registration
    return {
        "driver": {
            "kind": "user model",
            "model": str(d.skeleton.path),
            "body_map": d.body_map.name,
            "body_map_file": str(d.body_map.source),
            "held_segments": list(d.held),
            "unmapped_bodies": dict(d.body_map.unmapped),
            "registration": {
                "scale": reg.scale,
                "offset_mm": [float(v) for v in reg.offset_mm],
                "axis_error_deg": dict(reg.axis_error_deg),
                "joint_centre_distance_mm": dict(reg.centre_distance_mm),
                "reference": {n: d.skeleton.info(n).from_si(v) for n, v in reg.reference_si.items()},
            },
        }
    }


def add_parser(sub) -> None:
    p = sub.add_parser(
        "repose", help="reposition an avatar to named poses or a motion (.mot)", **epilog("repose", legend=True)
    )
    p.add_argument("avatar", help="preset:NAME or a labelled model file (joint_centre: node sets, or bones)")
    p.add_argument(
        "--pose",
        action="append",
        help="a named pose: standing, walking, running, sitting, squatting, deep_squat, cross_legged, arm_raise, "
        "reaching_overhead, arms_crossed (repeatable; a motion's middle frame)",
    )
    p.add_argument("--motion", type=Path, help="an OpenSim .mot motion")
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="a pose by coordinate values, degrees for rotations, metres for translations (repeatable; "
        "the pose 'set'; the others at their defaults; iavca skeleton coordinates lists them)",
    )
    p.add_argument(
        "--map",
        help="coordinate map of another model's motion (shipped name, e.g. rajagopal, or a TOML file); with --osim "
        "of another family, that model's body map (shipped: hamner, gait2392, rajagopal, pose2sim; default: detected)",
    )
    p.add_argument("--stride", type=int, default=1, help="every N-th frame of the motion")
    p.add_argument("--rate", type=float, help="resample the motion linearly at this rate (Hz) instead")
    p.add_argument("--start", type=float, help="first time of the motion to use (s)")
    p.add_argument("--end", type=float, help="last time of the motion to use (s)")
    p.add_argument(
        "--deformer",
        default=DEFAULT_DEFORMER,
        help=f"a registered deformer (iavca plugins); default {DEFAULT_DEFORMER}",
    )
    p.add_argument("--resolution", default="standard", help="for preset:NAME")
    p.add_argument("--overwrite", action="store_true", help="replace OUTDIR if it is not empty (the whole folder)")
    p.add_argument(
        "--osim",
        type=Path,
        help="an OpenSim model whose coordinates drive the avatar: a user's model of a known family (Hamner, "
        "gait2392, Rajagopal, LaiUhlrich/OpenCap, Pose2Sim; registered to the avatar) or iavca's scaled skeleton",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes sharing a motion's frames (default 1; see docs/cli.md)",
    )
    p.add_argument(
        "--improve",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="end with the finishing pass: relax, optimize, restore volume, smooth (default yes; a motion's frames "
        "after the first start from the frame before's and finish only where that misses a target)",
    )
    p.add_argument(
        "--volume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="restore each joint band's soft-tissue volume in the finishing pass (default yes)",
    )
    p.add_argument(
        "--skin-contact",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep the skin out of the body where a fold makes it overlap itself (default yes; 3-6 s a standard "
        "pose where it does)",
    )
    p.add_argument(
        "--fast",
        action="store_true",
        help="skinning, the repair and the needle lift only: no finishing pass, no skin contact unless asked "
        "(~0.5 s a standard frame; the records say finishing=none)",
    )
    p.add_argument("--k", action="store_true", help="also write each pose as an LS-DYNA deck (POSE.k)")
    p.add_argument("--split", action="store_true", help="with --k: the Parts/Elements/Nodes layout in POSE/")
    p.add_argument("--no-png", action="store_true", help="no picture of each pose")
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit non-zero when a frame keeps inverted elements, needles (altitude < 0.3 mm, dihedral < 2 deg), "
        "skin nodes inside the body or crossing skin triangles",
    )
    p.add_argument(
        "--strict-ranges", action="store_true", help="refuse motions outside the coordinate ranges instead of clamping"
    )
    p.add_argument("-o", "--output", type=Path, required=True)
    p.set_defaults(func=cmd_repose)
