"""``iavca skeleton ...``: scale the template to an avatar, pose it, picture it."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..avatars.load import avatar_joint_centres
from ..errors import InputError
from ..skeleton.poses import named_pose, named_poses
from .help import epilog

log = logging.getLogger(__name__)


def _opensim_log_follows_ours() -> None:
    """OpenSim prints '[info] Loaded model ...' on stdout; make it follow the CLI's log level.
    (Only the CLI does this: the library leaves the process-wide OpenSim logger alone.)"""
    from ..skeleton.bindings import opensim

    level = logging.getLogger().getEffectiveLevel()
    opensim.Logger.setLevelString({logging.DEBUG: "Debug", logging.INFO: "Info"}.get(level, "Warn"))


def cmd_scale(args: argparse.Namespace) -> int:
    from ..skeleton.scale import scale_skeleton

    _opensim_log_follows_ours()
    centres, mass, rest = avatar_joint_centres(args.avatar)
    mass = args.mass if args.mass is not None else mass
    if mass is None:
        raise InputError("the body mass is needed for this avatar", field="--mass", expected="a mass in kg")
    result = scale_skeleton(
        centres, mass, args.output, template=args.osim, rest_pose_deg=rest, overwrite=args.overwrite
    )
    print(result.format_table())
    print(f"wrote {result.path} (mass {result.mass_kg:g} kg; largest joint-centre error {result.max_error_mm:.2e} mm)")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from ..render import SkeletonPanel, render_skeletons
    from ..skeleton.model import Skeleton, resolve_motion
    from ..skeleton.motion import read_motion
    from ..skeleton.posemap import FrameMap

    _opensim_log_follows_ours()
    skeleton = Skeleton(args.osim)
    names = args.pose or list(named_poses())
    frame = FrameMap.default()
    index = {j: k for k, j in enumerate(skeleton.joints)}
    bones = tuple(
        (index[p], index[c])
        for c in skeleton.joints
        for p in skeleton.joints
        if skeleton.joint_parent[c] == skeleton.joint_child[p]
    )
    panels = []
    for name in names:
        frames = resolve_motion(skeleton, read_motion(named_pose(name)))
        k = len(frames) // 2
        fk = skeleton.forward_kinematics(frames[k].values)
        panels.append(
            SkeletonPanel(
                name if len(frames) == 1 else f"{name} (frame {k + 1}/{len(frames)})",
                frame.points(fk.joint_centres_m),
                bones,
            )
        )
    render_skeletons(panels, args.output, columns=min(5, len(panels)), overwrite=args.overwrite)
    print(f"wrote {args.output}")
    return 0


def cmd_coordinates(args: argparse.Namespace) -> int:
    import json

    from ..skeleton.model import Skeleton
    from .tables import format_table

    _opensim_log_follows_ours()
    skeleton = Skeleton(args.osim)
    rows = [
        {
            "name": c.name,
            "joint": c.joint,
            "unit": "deg" if c.rotational else "m",
            "min": c.from_si(c.range[0]),
            "max": c.from_si(c.range[1]),
            "default": c.from_si(c.default),
            "locked": c.locked,
            "coupled": c.dependent,
        }
        for c in skeleton.coordinates.values()
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    table = [
        [
            r["name"],
            r["joint"],
            r["unit"],
            f"{r['min']:g}",
            f"{r['max']:g}",
            f"{r['default']:g}",
            "locked" if r["locked"] else "coupler" if r["coupled"] else "--set",
        ]
        for r in rows
    ]
    print(format_table(table, ("coordinate", "joint", "unit", "min", "max", "default", "set by")))
    print(f"{len(rows)} coordinates of {skeleton.name}")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("skeleton", help="the OpenSim template skeleton: scale, show, list its coordinates")
    ss = p.add_subparsers(dest="skeleton_command", metavar="SUBCOMMAND", required=True)
    s = ss.add_parser(
        "scale", help="scale the template to an avatar's joint centres and mass", **epilog("skeleton scale")
    )
    s.add_argument(
        "avatar",
        help="preset:NAME, a model with joint_centre:<name> node sets, or a TOML/JSON table (mm)",
    )
    s.add_argument("-o", "--output", type=Path, required=True, help="the scaled .osim to write")
    s.add_argument("--mass", type=float, help="body mass in kg (default: the preset's)")
    s.add_argument("--osim", type=Path, help="the model to scale (default: the iavca template)")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_scale)
    s = ss.add_parser("show", help="render the skeleton in named poses (PNG)")
    s.add_argument("--pose", action="append", help="a named pose (repeatable; default: all)")
    s.add_argument("-o", "--output", type=Path, required=True)
    s.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    s.add_argument("--osim", type=Path, help="the model (default: the iavca template)")
    s.set_defaults(func=cmd_show)
    s = ss.add_parser(
        "coordinates",
        help="list a model's coordinates: range of motion, default, unit (what repose --set takes)",
        **epilog("skeleton coordinates"),
    )
    s.add_argument("--osim", type=Path, help="the model (default: the iavca template)")
    s.add_argument("--json", action="store_true", help="as JSON")
    s.set_defaults(func=cmd_coordinates)
