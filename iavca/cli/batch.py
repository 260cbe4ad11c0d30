"""``iavca batch PLAN.toml -o OUTDIR``: a population batch on dask.distributed."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .help import epilog


def cmd_batch(args: argparse.Namespace) -> int:
    from ..batch.run import EXAMPLE_PLAN, run_batch

    if args.example:
        sys.stdout.write(EXAMPLE_PLAN)
        return 0
    if not args.plan or not args.output:
        from ..errors import InputError

        raise InputError(
            "a plan and an output directory are needed",
            field="PLAN / -o",
            expected="iavca batch PLAN.toml -o OUTDIR",
            actual="missing",
        )
    rows, failed = run_batch(
        args.plan, args.output, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet
    )
    if not args.quiet:
        print(summary_table(rows))
        sheet = Path(args.output) / "contact_sheet.png"
        print(
            f"{len(rows)} cases, {failed} failed: {Path(args.output) / 'summary.csv'}, "
            f"{Path(args.output) / 'summary.png'}" + (f", {sheet}" if sheet.is_file() else "")
        )
    return 1 if failed else 0


def summary_table(rows: list[dict]) -> str:
    """The batch's summary rows as a text table (worst figures per case)."""
    from .tables import CASE_COLUMNS, format_table

    def number(row: dict, key: str, spec: str, scale: float = 1.0) -> str:
        value = row.get(key)
        return "" if value in ("", None) else format(scale * float(value), spec)

    body = [
        [
            r["case"],
            str(r.get("inverted", "")),
            number(r, "share_sj_below_0_2", ".2f", 100),
            number(r, "min_scaled_jacobian", ".3f"),
            number(r, "min_altitude_mm", ".3f"),
            number(r, "soft_volume_change", ".2f", 100),
            number(r, "bone_rigidity_error_mm", ".1e"),
            str(r.get("soft_nodes_inside_bone", "")),
            str(r.get("skin_nodes_inside_body", "")),
            str(r.get("skin_faces_crossing", "")),
            number(r, "skin_repair_mm", ".1f"),
            number(r, "volume_bulge_mm", "+.1f"),
            number(r, "fidelity_deg", ".1e"),
            number(r, "seconds", ".1f"),
            (r.get("error") or "")[:60],
        ]
        for r in rows
    ]
    return format_table(body, CASE_COLUMNS)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "batch",
        help="avatars x poses/motions x deformers on dask.distributed (resumable)",
        **epilog("batch", legend=True),
    )
    p.add_argument("plan", nargs="?", type=Path, help="the plan (TOML); see --example")
    p.add_argument("-o", "--output", type=Path)
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (one thread each)")
    p.add_argument("--scheduler", help="use an existing cluster: tcp://HOST:PORT")
    p.add_argument("--example", action="store_true", help="print a commented example plan")
    p.set_defaults(func=cmd_batch)
