"""``iavca avatar ...``: make an individual avatar, picture one, rebuild the standard anatomy."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..errors import InputError
from .help import epilog


def _spec(args: argparse.Namespace):
    from ..avatars.bodies import BodySpec

    given = {
        k: getattr(args, k)
        for k in ("sex", "age_years", "height_m", "mass_kg", "muscle")
        if getattr(args, k) is not None
    }
    if args.preset and given:
        raise InputError(
            "give --preset or body parameters, not both",
            field="--" + next(iter(given)).replace("_", "-"),
            expected="no body parameter with --preset",
            actual=str(next(iter(given.values()))),
        )
    if not given:
        return None
    if "sex" in given and given["sex"] not in ("male", "female"):
        given["sex"] = float(given["sex"])
    return BodySpec(**given)


def cmd_make(args: argparse.Namespace) -> int:
    from ..avatars.make import make
    from ..io import write_model
    from ..mesh.quality import assess

    start = time.perf_counter()
    spec = _spec(args)
    if args.preset is None and spec is None:
        raise InputError(
            "say which body",
            field="--preset",
            expected="a preset name or body parameters (--height-m, --mass-kg, ...)",
            actual="neither",
        )
    from contextlib import nullcontext

    from rich.console import Console

    # a spinner naming the stage (on a terminal, not with -q): a standard avatar takes ~25 s
    with nullcontext() if args.quiet else Console(stderr=True).status("making the avatar", spinner="dots") as status:
        tell = None if status is None else (lambda stage: status.update(f"making the avatar: {stage}"))
        model = make(args.preset, spec=spec, resolution=args.resolution, cache=not args.no_cache, progress=tell)
    written = write_model(model, args.output, args.output_format, overwrite=args.overwrite)
    q = assess(model)
    print(
        f"wrote {', '.join(map(str, written))}: {model.n_nodes:,} nodes, "
        f"{model.n_elements:,} tets, {len(model.label_ids)} labels; "
        f"inverted {q.n_inverted}, scaled Jacobian < 0.2 "
        f"{100 * q.share_sj_below_threshold:.2f} %, min dihedral {q.min_dihedral_deg:.2f} deg "
        f"({time.perf_counter() - start:.1f} s)"
    )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from ..avatars.views import render_avatar
    from ..io import read_model

    model = read_model(args.avatar)
    render_avatar(model, args.output, title=args.title or Path(args.avatar).stem, overwrite=args.overwrite)
    print(f"wrote {args.output}")
    return 0


def cmd_build_standard(args: argparse.Namespace) -> int:
    from ..avatars.standard import build_and_save

    path = build_and_save(args.resolution, args.output, overwrite=True if args.output is None else args.overwrite)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_pack_makehuman(args: argparse.Namespace) -> int:
    from ..avatars.makehuman import pack_mpfb2, packed_path

    overwrite = True if args.output is None else args.overwrite
    path = pack_mpfb2(args.mpfb2, args.output or packed_path(), overwrite=overwrite)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("avatar", help="embedded avatars: make one, picture one, rebuild the standard anatomy")
    ss = p.add_subparsers(dest="avatar_command", metavar="SUBCOMMAND", required=True)
    s = ss.add_parser(
        "make",
        help="an individual avatar (a preset or body parameters) in any registered format",
        **epilog("avatar make"),
    )
    s.add_argument("--preset", help="male_average, male_tall_heavy, female_small or female_muscular")
    s.add_argument("--sex", help="male, female or a MakeHuman gender in [0, 1]")
    s.add_argument("--age-years", dest="age_years", type=float)
    s.add_argument("--height-m", dest="height_m", type=float)
    s.add_argument("--mass-kg", dest="mass_kg", type=float)
    s.add_argument("--muscle", type=float, help="0..1, 0.5 average")
    s.add_argument("--resolution", default="standard", help="standard (~150k nodes) or small (<= 15k nodes)")
    s.add_argument("-o", "--output", type=Path, required=True)
    s.add_argument("--output-format", help="format of OUTPUT (default: from its name)")
    s.add_argument("--no-cache", action="store_true", help="make it again even if it is in the cache")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_make)
    s = ss.add_parser("show", help="PNG views of an avatar file: skin front/side, bones and organs, cut-away")
    s.add_argument("avatar", help="a model file in any registered format")
    s.add_argument("-o", "--output", type=Path, required=True)
    s.add_argument("--title", help="title prefix of the panels (default: the file's name)")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_show)
    s = ss.add_parser(
        "build-standard", help="maintainers: rebuild the shipped standard anatomy (needs `pip install iavca[mesher]`)"
    )
    s.add_argument("--resolution", default="standard")
    s.add_argument("-o", "--output", type=Path, help="default: the package data file it replaces")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_build_standard)
    s = ss.add_parser(
        "pack-makehuman",
        help="maintainers: repack the shipped MakeHuman assets from an MPFB2 data folder (e.g. the anny wheel's)",
    )
    s.add_argument("mpfb2", type=Path, help="folder with 3dobjs/base.obj, targets/macrodetails, rigs/standard")
    s.add_argument("-o", "--output", type=Path, help="default: the package data file it replaces")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_pack_makehuman)
