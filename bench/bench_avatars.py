"""Embedded avatars: every preset at both resolutions, then a sweep of random parametric bodies.

Prints, per preset and resolution: nodes, tets, labels, total volume against mass / 1.01 kg/L,
bone volume share, quality (inverted, share below scaled Jacobian 0.2, min dihedral), the
explicit time step (smallest altitude, elements below 0.5 mm, the step over the deformable
tissues at their wave speeds, the mass LS-DYNA's DT2MS would add to run at 0.3 us), the skin
overlapping itself (skin nodes inside the body / skin triangle pairs crossing), time to make
(uncached); then the sweep's worst figures. Usage:

    .venv/bin/python bench/bench_avatars.py [--sweep N] [--resolution small|standard|both] [--png DIR]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from iavca.avatars.bodies import BODY_DENSITY_KG_PER_L, BodySpec, preset, presets
from iavca.avatars.make import make_individual
from iavca.avatars.store import load
from iavca.errors import InputError
from iavca.io.materials import explicit_time_step, load_materials
from iavca.mesh.quality import assess, signed_volumes


def volumes(model, std) -> tuple[float, float, dict[str, float]]:
    """(total L, bone share, label name -> L)."""
    v = signed_volumes(model.nodes_mm, model.tets)
    per = np.bincount(model.labels, weights=v) / 1e6
    named = {model.label_names[int(k)]: float(per[k]) for k in model.label_ids}
    bone = float(sum(per[k] for k in std.bone_labels if k < len(per)))
    return float(v.sum() / 1e6), bone / float(v.sum() / 1e6), named


def row(name: str, spec: BodySpec, resolution: str, png_dir: str | None) -> dict:
    std = load(resolution)
    start = time.perf_counter()
    model, report = make_individual(spec, resolution, title=name)
    seconds = time.perf_counter() - start
    q = assess(model)
    step = explicit_time_step(model, load_materials(), target_us=0.3)
    total, bone_share, named = volumes(model, std)
    expected = spec.mass_kg / BODY_DENSITY_KG_PER_L
    if png_dir:
        from iavca.avatars.views import render_avatar

        render_avatar(model, f"{png_dir}/{name}_{resolution}.png", title=f"{name} ({resolution})", overwrite=True)
    return dict(
        name=name,
        resolution=resolution,
        nodes=model.n_nodes,
        tets=model.n_elements,
        labels=len(model.label_ids),
        volume_l=total,
        expected_l=expected,
        bone_share=bone_share,
        inverted=q.n_inverted,
        below=q.share_sj_below_threshold,
        min_dihedral=q.min_dihedral_deg,
        min_altitude=q.min_altitude_mm,
        below_half_mm=int(q.altitudes_below_mm["0.5"]),
        dt_us=step.dt_us,
        added_mass=step.added_mass_share,
        skin_overlap=(q.skin_nodes_inside_body, q.skin_faces_crossing),
        inverted_before=report.inverted_before_repair,
        seconds=seconds,
        named=named,
    )


def print_rows(rows: list[dict]) -> None:
    print(
        "| avatar | resolution | nodes | tets | labels | volume L (mass/1.01) | bone "
        "share | inverted (before repair) | SJ < 0.2 | min dihedral deg | min altitude mm | < 0.5 mm "
        "| dt us | added mass at 0.3 us | skin in body / crossing | time s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['name']} | {r['resolution']} | {r['nodes']:,} | {r['tets']:,} "
            f"| {r['labels']} | {r['volume_l']:.1f} ({r['expected_l']:.1f}, "
            f"{100 * (r['volume_l'] / r['expected_l'] - 1):+.1f} %) | "
            f"{100 * r['bone_share']:.1f} % | {r['inverted']} ({r['inverted_before']}) | "
            f"{100 * r['below']:.2f} % | {r['min_dihedral']:.2f} | {r['min_altitude']:.3f} | "
            f"{r['below_half_mm']:,} | {r['dt_us']:.3f} | {100 * r['added_mass']:.4f} % | "
            f"{r['skin_overlap'][0]} / {r['skin_overlap'][1]} | {r['seconds']:.1f} |"
        )


def random_specs(seed: int = 1):
    """Random adults (seeded): sex, age 18-70, stature, BMI 18.5-32, muscle 0.2-0.9."""
    rng = np.random.default_rng(seed)
    while True:
        sex = str(rng.choice(["male", "female"]))
        height = float(rng.uniform(1.50, 1.95) if sex == "male" else rng.uniform(1.45, 1.85))
        bmi = float(rng.uniform(18.5, 32.0))
        yield BodySpec(
            sex=sex,
            age_years=round(float(rng.uniform(18, 70)), 1),
            height_m=round(height, 3),
            mass_kg=round(bmi * height**2, 1),
            muscle=round(float(rng.uniform(0.2, 0.9)), 2),
        )


def sweep_rows(n: int, resolution: str) -> tuple[list[dict], list[BodySpec]]:
    """Rows of the first ``n`` random bodies MakeHuman can reach, and the ones it cannot."""
    rows, unreachable = [], []
    for spec in random_specs():
        if len(rows) == n:
            break
        try:
            rows.append(
                row(
                    f"body{len(rows):02d} ({spec.sex[0]}, {spec.height_m:.2f} m, {spec.mass_kg:.0f} kg)",
                    spec,
                    resolution,
                    None,
                )
            )
        except InputError:
            unreachable.append(spec)
    return rows, unreachable


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sweep", type=int, default=20)
    parser.add_argument("--resolution", default="both")
    parser.add_argument("--sweep-resolution", default="standard")
    parser.add_argument("--png", help="directory for a PNG of every preset")
    parser.add_argument("--volumes", action="store_true", help="print per-label volumes of each preset")
    parser.add_argument("--no-presets", dest="presets", action="store_false", help="only the sweep")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    resolutions = ["small", "standard"] if args.resolution == "both" else [args.resolution]
    rows = [row(name, preset(name), res, args.png) for res in resolutions for name in presets()] if args.presets else []
    if rows:
        print_rows(rows)
    if args.volumes and rows:
        names = sorted({k for r in rows for k in r["named"]})
        print("\n| label | " + " | ".join(f"{r['name']} {r['resolution']}" for r in rows) + " |")
        print("|---|" + "---|" * len(rows))
        for n in names:
            print(f"| {n} | " + " | ".join(f"{r['named'].get(n, 0.0):.3f}" for r in rows) + " |")
    if args.sweep:
        sweep, unreachable = sweep_rows(args.sweep, args.sweep_resolution)
        print(
            f"\nSweep of {len(sweep)} random parametric bodies at {args.sweep_resolution} "
            f"({len(unreachable)} draws MakeHuman cannot reach, skipped):"
        )
        print_rows(sweep)
        worst = max(sweep, key=lambda r: (r["inverted"], r["below"]))
        print(
            f"\nworst: inverted {max(r['inverted'] for r in sweep)}, "
            f"SJ < 0.2 {100 * max(r['below'] for r in sweep):.2f} %, "
            f"min dihedral {min(r['min_dihedral'] for r in sweep):.2f} deg, "
            f"min altitude {min(r['min_altitude'] for r in sweep):.3f} mm "
            f"({max(r['below_half_mm'] for r in sweep)} elements below 0.5 mm at most), "
            f"dt {min(r['dt_us'] for r in sweep):.3f} us, "
            f"skin in body / crossing at most {max(r['skin_overlap'][0] for r in sweep)} / "
            f"{max(r['skin_overlap'][1] for r in sweep)}, "
            f"slowest {max(r['seconds'] for r in sweep):.1f} s ({worst['name']})"
        )


if __name__ == "__main__":
    main()
