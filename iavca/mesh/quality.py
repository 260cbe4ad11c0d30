"""Tetrahedral mesh quality: the report over a model (:func:`assess`) and, re-exported from
:mod:`iavca.mesh.metrics`, the per-element metrics it is made of.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from .metrics import (  # noqa: F401 - the metrics are part of this module's API
    altitudes,
    aspect_ratios,
    corners,
    degenerate_elements,
    dihedral_angles,
    inverted_elements,
    min_max_dihedral,
    scaled_jacobians,
    signed_volumes,
    volumes_and_scaled_jacobians,
)
from .model import FEModel

#: Scaled-Jacobian threshold the project's quality targets use.
SJ_THRESHOLD = 0.2
#: Altitudes (mm) the report counts the elements below: 0.5 mm is what a 0.3 us explicit time
#: step needs at soft tissue's ~1.5 km/s wave speed.
ALTITUDE_BOUNDS_MM = ("0.1", "0.5", "1")


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {k: float("nan") for k in ("min", "p1", "p5", "p50", "max")}
    q = np.percentile(values, [0, 1, 5, 50, 100])
    return dict(zip(("min", "p1", "p5", "p50", "max"), (float(x) for x in q)))


@dataclass(frozen=True)
class QualityReport:
    """Quality of one mesh (one pose or frame).

    Angles in degrees, volumes in mm^3. ``label_volumes_mm3`` maps tissue name -> volume.
    """

    n_elements: int
    n_inverted: int
    n_degenerate: int
    scaled_jacobian: Mapping[str, float]
    share_sj_below_threshold: float
    sj_threshold: float
    min_dihedral_deg: float
    p1_min_dihedral_deg: float
    max_dihedral_deg: float
    max_aspect_ratio: float
    p99_aspect_ratio: float
    volume_mm3: float
    label_volumes_mm3: Mapping[str, float] = field(default_factory=dict)
    #: smallest and median element altitude (mm; 3 V / largest face area: an explicit solver's
    #: characteristic length) and how many elements fall below 0.1, 0.5 and 1 mm
    min_altitude_mm: float = float("nan")
    median_altitude_mm: float = float("nan")
    altitudes_below_mm: Mapping[str, int] = field(default_factory=dict)
    #: the body overlapping itself (:mod:`iavca.mesh.overlap`): skin nodes strictly inside one of
    #: its elements and pairs of skin triangles crossing each other (both 0 for a sound mesh)
    skin_nodes_inside_body: int = 0
    skin_faces_crossing: int = 0

    @property
    def ok(self) -> bool:
        """No inverted and no degenerate element."""
        return self.n_inverted == 0 and self.n_degenerate == 0

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, allow_nan=True)

    def format_table(self, *, labels: bool = True) -> str:
        """A plain-text table of the figures (and per-label volumes)."""
        sj = self.scaled_jacobian
        rows = [
            ("elements", f"{self.n_elements:,}"),
            ("inverted", f"{self.n_inverted:,}"),
            ("degenerate", f"{self.n_degenerate:,}"),
            (
                "scaled Jacobian min / p1 / p5 / median",
                f"{sj['min']:.4f} / {sj['p1']:.4f} / {sj['p5']:.4f} / {sj['p50']:.4f}",
            ),
            (f"share scaled Jacobian < {self.sj_threshold:g}", f"{100 * self.share_sj_below_threshold:.3f} %"),
            ("min dihedral (min / p1)", f"{self.min_dihedral_deg:.3f} / {self.p1_min_dihedral_deg:.3f} deg"),
            ("max dihedral", f"{self.max_dihedral_deg:.3f} deg"),
            ("aspect ratio (p99 / max)", f"{self.p99_aspect_ratio:.3f} / {self.max_aspect_ratio:.3f}"),
            ("altitude min / median", f"{self.min_altitude_mm:.4f} / {self.median_altitude_mm:.3f} mm"),
            (
                "elements with altitude < 0.1 / 0.5 / 1 mm",
                " / ".join(f"{self.altitudes_below_mm.get(k, 0):,}" for k in ALTITUDE_BOUNDS_MM),
            ),
            (
                "skin nodes inside the body / skin triangle pairs crossing",
                f"{self.skin_nodes_inside_body:,} / {self.skin_faces_crossing:,}",
            ),
            ("volume", f"{self.volume_mm3 / 1e6:.4f} L"),
        ]
        if labels:
            rows += [(f"  {name}", f"{vol / 1e3:,.1f} cm3") for name, vol in self.label_volumes_mm3.items()]
        width = max(len(r[0]) for r in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def label_volumes(model: FEModel, volumes_mm3: np.ndarray | None = None) -> dict[str, float]:
    """Tissue name -> summed signed element volume (mm^3), of ``volumes_mm3`` (M,) if given,
    else the model's own (cached) element volumes."""
    vol = model.volumes_mm3 if volumes_mm3 is None else volumes_mm3
    per_label = np.bincount(model.label_index, weights=vol, minlength=len(model.label_ids))
    return {model.label_name(label): float(v) for label, v in zip(model.label_ids.tolist(), per_label)}


@dataclass(frozen=True)
class ElementShapes:
    """Per-element figures of one mesh, each (M,): signed volume mm^3, scaled Jacobian,
    smallest and largest dihedral angle (rad), and which elements are degenerate or inverted."""

    volumes_mm3: np.ndarray
    scaled_jacobians: np.ndarray
    min_dihedral: np.ndarray
    max_dihedral: np.ndarray

    @property
    def degenerate(self) -> np.ndarray:
        return degenerate_elements(self.scaled_jacobians)

    @property
    def inverted(self) -> np.ndarray:
        return inverted_elements(self.volumes_mm3, self.scaled_jacobians)


def element_shapes(nodes: np.ndarray, tets: np.ndarray) -> ElementShapes:
    """The :class:`ElementShapes` of ``tets`` over ``nodes`` (two compiled passes)."""
    return ElementShapes(*volumes_and_scaled_jacobians(nodes, tets), *min_max_dihedral(nodes, tets))


def assess(model: FEModel, *, sj_threshold: float = SJ_THRESHOLD) -> QualityReport:
    """Compute every metric of ``model`` and summarise them in a :class:`QualityReport`."""
    from .overlap import crossing_skin_faces, skin_inside_body

    shapes = element_shapes(model.nodes_mm, model.tets)
    vol, sj, dmin, dmax = shapes.volumes_mm3, shapes.scaled_jacobians, shapes.min_dihedral, shapes.max_dihedral
    ar = aspect_ratios(model.nodes_mm, model.tets)
    degenerate, inverted = shapes.degenerate, shapes.inverted
    finite_ar = ar[np.isfinite(ar)]
    m = max(model.n_elements, 1)
    h = altitudes(model.nodes_mm, model.tets)
    return QualityReport(
        n_elements=model.n_elements,
        n_inverted=int(inverted.sum()),
        n_degenerate=int(degenerate.sum()),
        scaled_jacobian=_percentiles(sj),
        share_sj_below_threshold=float(np.count_nonzero(sj < sj_threshold) / m),
        sj_threshold=sj_threshold,
        min_dihedral_deg=float(np.degrees(dmin.min())) if dmin.size else float("nan"),
        p1_min_dihedral_deg=float(np.degrees(np.percentile(dmin, 1))) if dmin.size else float("nan"),
        max_dihedral_deg=float(np.degrees(dmax.max())) if dmax.size else float("nan"),
        max_aspect_ratio=float(ar.max()) if ar.size else float("nan"),
        p99_aspect_ratio=float(np.percentile(finite_ar, 99)) if finite_ar.size else float("nan"),
        volume_mm3=float(vol.sum()),
        label_volumes_mm3=label_volumes(model, vol),
        min_altitude_mm=float(h.min()) if h.size else float("nan"),
        median_altitude_mm=float(np.median(h)) if h.size else float("nan"),
        altitudes_below_mm={k: int(np.count_nonzero(h < float(k))) for k in ALTITUDE_BOUNDS_MM},
        skin_nodes_inside_body=int(skin_inside_body(model).size),
        skin_faces_crossing=len(crossing_skin_faces(model)),
    )


@dataclass(frozen=True)
class QualityDelta:
    """Change from ``before`` to ``after`` (e.g. rest pose -> deformed pose)."""

    before: QualityReport
    after: QualityReport

    @property
    def new_inverted(self) -> int:
        return self.after.n_inverted - self.before.n_inverted

    @property
    def volume_change(self) -> float:
        """Relative change of the total volume (0.01 = +1 %)."""
        return self.after.volume_mm3 / self.before.volume_mm3 - 1.0

    @property
    def label_volume_change(self) -> dict[str, float]:
        """tissue name -> relative volume change."""
        b, a = self.before.label_volumes_mm3, self.after.label_volumes_mm3
        return {k: (a[k] / b[k] - 1.0 if b[k] else float("nan")) for k in b if k in a}

    def to_dict(self) -> dict:
        return {
            "before": self.before.to_dict(),
            "after": self.after.to_dict(),
            "new_inverted": self.new_inverted,
            "volume_change": self.volume_change,
            "label_volume_change": self.label_volume_change,
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def format_table(self) -> str:
        b, a = self.before, self.after
        rows = [
            ("", "before", "after"),
            ("inverted", f"{b.n_inverted:,}", f"{a.n_inverted:,}"),
            ("degenerate", f"{b.n_degenerate:,}", f"{a.n_degenerate:,}"),
            ("scaled Jacobian min", f"{b.scaled_jacobian['min']:.4f}", f"{a.scaled_jacobian['min']:.4f}"),
            ("scaled Jacobian p1", f"{b.scaled_jacobian['p1']:.4f}", f"{a.scaled_jacobian['p1']:.4f}"),
            (
                f"share SJ < {a.sj_threshold:g}",
                f"{100 * b.share_sj_below_threshold:.3f} %",
                f"{100 * a.share_sj_below_threshold:.3f} %",
            ),
            ("min dihedral deg", f"{b.min_dihedral_deg:.3f}", f"{a.min_dihedral_deg:.3f}"),
            ("volume L", f"{b.volume_mm3 / 1e6:.4f}", f"{a.volume_mm3 / 1e6:.4f} ({100 * self.volume_change:+.3f} %)"),
        ]
        rows += [(f"  {k}", "", f"{100 * v:+.3f} %") for k, v in self.label_volume_change.items()]
        w0 = max(len(r[0]) for r in rows)
        w1 = max(len(r[1]) for r in rows)
        return "\n".join(f"{r[0]:<{w0}}  {r[1]:>{w1}}  {r[2]}" for r in rows)
