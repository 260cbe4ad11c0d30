"""Tetrahedral mesh quality, vectorized over all elements.

Every metric takes ``nodes`` (N, 3) float64 and ``tets`` (M, 4) 0-based int connectivity and
returns one value per element. Definitions:

* signed volume: ``det(p1 - p0, p2 - p0, p3 - p0) / 6`` (positive for VTK/LS-DYNA ordering).
* scaled Jacobian: the Verdict/VTK definition (``sqrt(2) * 6V`` over the largest product of
  the three edge lengths meeting at a corner); 1 for a regular tet, negative when inverted.
* dihedral angles: the exact angle between the two faces at each of the six edges, from the
  face normals (``pi - angle(n_i, n_j)``); VTK's ``min_angle`` is a face angle, not this.
* aspect ratio: the Verdict/VTK definition, ``sqrt(6)/12 * longest edge * sum of the four
  face-area doubles / |6V|`` (1 for a regular tet), taken on ``|V|`` so that inverted tets
  still get a finite value.

A degenerate element (all corners coincide) gets scaled Jacobian 0 and aspect ratio ``inf``
(VTK returns 1e30 for both).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .model import FEModel

#: Scaled-Jacobian threshold the project's quality targets use.
SJ_THRESHOLD = 0.2

#: For each of the 6 edges (a, b) of a tet, the two corners off the edge (c, d); the
#: dihedral angle at edge (a, b) is between the faces opposite c and opposite d.
_EDGE_OPPOSITE_CORNERS = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])


def corners(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(4, M, 3) corner coordinates of each tet."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets)
    return nodes[tets.T]


def _det(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Row-wise ``a . (b x c)`` of (M, 3) arrays."""
    return (
        a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1])
        + a[:, 1] * (b[:, 2] * c[:, 0] - b[:, 0] * c[:, 2])
        + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])
    )


def _sq(v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", v, v)


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M,) signed volume of each tet (units of ``nodes`` cubed); negative = inverted."""
    return volumes_and_scaled_jacobians(nodes, tets)[0]


def scaled_jacobians(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M,) Verdict scaled Jacobian in [-1, 1]; 1 regular, <= 0 inverted or flat."""
    return volumes_and_scaled_jacobians(nodes, tets)[1]


def volumes_and_scaled_jacobians(nodes: np.ndarray, tets: np.ndarray, which: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """((K,) :func:`signed_volumes`, (K,) :func:`scaled_jacobians`) of the elements ``which``
    (K,) indices of ``tets`` (M, 4) (default all), from one compiled pass over their corners
    (:func:`iavca.kernels.volumes_and_sj`)."""
    from .kernels import volumes_and_sj

    nodes, tets, which = _compiled_inputs(nodes, tets, which)
    volumes, sj = np.empty(which.size), np.empty(which.size)
    bad = volumes_and_sj(nodes, tets, which, volumes, sj)
    if bad >= 0:
        raise IndexError(f"element {which[bad]}: element or node index out of range ({len(tets)} elements, {len(nodes)} nodes)")
    return volumes, sj


def _sj_from_corners(p: np.ndarray, *, with_volumes: bool = False):
    e0 = p[1] - p[0]
    e1 = p[2] - p[1]
    e2 = p[0] - p[2]
    e3 = p[3] - p[0]
    e4 = p[3] - p[1]
    e5 = p[3] - p[2]
    jac = _det(e3, e2, e0)
    l0, l1, l2, l3, l4, l5 = (_sq(e) for e in (e0, e1, e2, e3, e4, e5))
    corner = np.maximum.reduce([l0 * l2 * l3, l0 * l1 * l4, l1 * l2 * l5, l3 * l4 * l5])
    length = np.maximum(np.sqrt(corner), np.abs(jac))
    out = np.zeros_like(jac)
    ok = length > np.finfo(np.float64).tiny
    out[ok] = np.sqrt(2.0) * jac[ok] / length[ok]
    return (jac / 6.0, out) if with_volumes else out  # jac = det(p1 - p0, p2 - p0, p3 - p0) = 6 V


def _compiled_inputs(nodes, tets, which) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``nodes`` (N, 3) float64, ``tets`` (M, 4) int64 and ``which`` (K,) int64 (default all
    elements), contiguous, as the compiled loops take them."""
    tets = np.ascontiguousarray(tets, dtype=np.int64).reshape(-1, 4)
    which = np.arange(len(tets)) if which is None else np.ascontiguousarray(which, dtype=np.int64).ravel()
    return np.ascontiguousarray(nodes, dtype=np.float64), tets, which


def aspect_ratios(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M,) Verdict tet aspect ratio (1 regular, grows without bound; ``inf`` if flat)."""
    return _aspect_from_corners(corners(nodes, tets))


def _aspect_from_corners(p: np.ndarray) -> np.ndarray:
    ab, ac, ad = p[1] - p[0], p[2] - p[0], p[3] - p[0]
    bc, bd, cd = p[2] - p[1], p[3] - p[1], p[3] - p[2]
    det = np.abs(_det(ab, ac, ad))
    longest = np.sqrt(np.maximum.reduce([_sq(e) for e in (ab, ac, ad, bc, bd, cd)]))
    area2 = sum(np.sqrt(_sq(np.cross(u, v))) for u, v in ((ab, bc), (ab, ad), (ac, ad), (bc, cd)))
    out = np.full_like(det, np.inf)
    ok = det > np.finfo(np.float64).tiny
    out[ok] = (np.sqrt(6.0) / 12.0) * longest[ok] * area2[ok] / det[ok]
    return out


def dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M, 6) dihedral angles in radians at the edges (0,1),(0,2),(0,3),(1,2),(1,3),(2,3).

    NaN where one of the two faces has zero area.
    """
    return _dihedrals_from_corners(corners(nodes, tets))


def _dihedrals_from_corners(p: np.ndarray) -> np.ndarray:
    """(M, 6) dihedral angles from (4, M, 3) corners, computed per component (structure of
    arrays: 3 x 3 algebra on (M,) vectors is what numpy does fastest)."""
    x = [[p[k][:, i] for i in range(3)] for k in range(4)]  # x[corner][axis] (M,)

    def sub(a: int, b: int) -> list[np.ndarray]:
        return [x[a][i] - x[b][i] for i in range(3)]

    def cross(u: list[np.ndarray], v: list[np.ndarray]) -> list[np.ndarray]:
        return [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]

    # Outward normals (for positive orientation) of the faces opposite corners 0..3.
    normals = [cross(sub(2, 1), sub(3, 1)), cross(sub(3, 0), sub(2, 0)), cross(sub(1, 0), sub(3, 0)), cross(sub(2, 0), sub(1, 0))]
    square = [n[0] ** 2 + n[1] ** 2 + n[2] ** 2 for n in normals]
    out = np.empty((p.shape[1], 6))
    for edge, (i, j) in enumerate(_EDGE_OPPOSITE_CORNERS):
        a, b = normals[i], normals[j]
        c = cross(a, b)
        angle = np.pi - np.arctan2(np.sqrt(c[0] ** 2 + c[1] ** 2 + c[2] ** 2), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
        angle[(square[i] == 0) | (square[j] == 0)] = np.nan
        out[:, edge] = angle
    return out


def min_max_dihedral(nodes: np.ndarray, tets: np.ndarray, which: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """((M,) minimum, (M,) maximum) dihedral angle of each tet, radians (0 and pi if a face
    has no area); of the elements ``which`` (K,) indices only, if given (compiled:
    :func:`iavca.kernels.min_max_dihedrals`)."""
    from .kernels import min_max_dihedrals

    nodes, tets, which = _compiled_inputs(nodes, tets, which)
    smallest, largest = np.empty(which.size), np.empty(which.size)
    min_max_dihedrals(nodes, tets, which, _EDGE_OPPOSITE_CORNERS, smallest, largest)
    return smallest, largest


# ---------------------------------------------------------------------------- report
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
            ("scaled Jacobian min / p1 / p5 / median", f"{sj['min']:.4f} / {sj['p1']:.4f} / {sj['p5']:.4f} / {sj['p50']:.4f}"),
            (f"share scaled Jacobian < {self.sj_threshold:g}", f"{100 * self.share_sj_below_threshold:.3f} %"),
            ("min dihedral (min / p1)", f"{self.min_dihedral_deg:.3f} / {self.p1_min_dihedral_deg:.3f} deg"),
            ("max dihedral", f"{self.max_dihedral_deg:.3f} deg"),
            ("aspect ratio (p99 / max)", f"{self.p99_aspect_ratio:.3f} / {self.max_aspect_ratio:.3f}"),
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


def degenerate_elements(sj: np.ndarray) -> np.ndarray:
    """(M,) bool: elements whose scaled Jacobian ``sj`` (M,) is (numerically) zero."""
    from .model import DEGENERATE_SCALED_JACOBIAN

    return np.abs(sj) < DEGENERATE_SCALED_JACOBIAN


def inverted_elements(volumes_mm3: np.ndarray, sj: np.ndarray) -> np.ndarray:
    """(M,) bool: elements of negative signed volume that are not degenerate."""
    return (volumes_mm3 < 0) & ~degenerate_elements(sj)


def element_shapes(nodes: np.ndarray, tets: np.ndarray) -> ElementShapes:
    """The :class:`ElementShapes` of ``tets`` over ``nodes`` (two compiled passes)."""
    return ElementShapes(*volumes_and_scaled_jacobians(nodes, tets), *min_max_dihedral(nodes, tets))


def assess(model: FEModel, *, sj_threshold: float = SJ_THRESHOLD) -> QualityReport:
    """Compute every metric of ``model`` and summarise them in a :class:`QualityReport`."""
    shapes = element_shapes(model.nodes_mm, model.tets)
    vol, sj, dmin, dmax = shapes.volumes_mm3, shapes.scaled_jacobians, shapes.min_dihedral, shapes.max_dihedral
    ar = aspect_ratios(model.nodes_mm, model.tets)
    degenerate, inverted = shapes.degenerate, shapes.inverted
    finite_ar = ar[np.isfinite(ar)]
    m = max(model.n_elements, 1)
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
            (f"share SJ < {a.sj_threshold:g}", f"{100 * b.share_sj_below_threshold:.3f} %", f"{100 * a.share_sj_below_threshold:.3f} %"),
            ("min dihedral deg", f"{b.min_dihedral_deg:.3f}", f"{a.min_dihedral_deg:.3f}"),
            ("volume L", f"{b.volume_mm3 / 1e6:.4f}", f"{a.volume_mm3 / 1e6:.4f} ({100 * self.volume_change:+.3f} %)"),
        ]
        rows += [(f"  {k}", "", f"{100 * v:+.3f} %") for k, v in self.label_volume_change.items()]
        w0 = max(len(r[0]) for r in rows)
        w1 = max(len(r[1]) for r in rows)
        return "\n".join(f"{r[0]:<{w0}}  {r[1]:>{w1}}  {r[2]}" for r in rows)
