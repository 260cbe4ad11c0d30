"""Quality of a deformed pose against its rest pose: what the report's Figure 9 judges by eye,
as numbers.

* inverted tets, scaled-Jacobian minimum and 1st percentile, smallest dihedral;
* soft-tissue nodes inside bone (a soft-tissue node strictly inside a deformed bone tet);
* soft-tissue volume change and per-tissue volume change;
* bone rigidity error: the largest distance between a bone node and where its segment's
  rigid transform puts it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from .model import FEModel
from .quality import assess, label_volumes
from .segmentation import Segmentation
from .transforms import SegmentTransforms


#: A small generic offset (mm) used to tell points on internal faces from points on the surface.
_NUDGE_MM = 1e-6 * np.array([0.3137, 0.5281, 0.7887])


def points_in_tets(points: np.ndarray, nodes: np.ndarray, tets: np.ndarray, *, eps: float = 1e-9) -> np.ndarray:
    """(K,) bool: which ``points`` (K, 3) lie inside the solid made of ``tets`` over ``nodes``.

    A point inside a tet (every barycentric coordinate above ``eps``) is inside. A point on a
    face or edge between tets of the solid (e.g. on an internal face) is inside when the point
    nudged by a tiny offset both ways lands strictly inside; a point on the solid's surface
    is not inside.
    """
    points = np.asarray(points, dtype=np.float64)
    if not len(points) or not len(tets):
        return np.zeros(len(points), bool)
    p = np.asarray(nodes, dtype=np.float64)[tets]  # (M, 4, 3)
    centroid = p.mean(axis=1)
    radius = float(np.sqrt(((p - centroid[:, None]) ** 2).sum(axis=2)).max()) + 1e-3
    tree = cKDTree(centroid)
    strict = [_strictly_inside(q, p, tree, radius, eps) for q in (points, points + _NUDGE_MM, points - _NUDGE_MM)]
    return strict[0] | (strict[1] & strict[2])


def _strictly_inside(points: np.ndarray, p: np.ndarray, tree: cKDTree, radius: float, eps: float) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    near, _ = tree.query(points, distance_upper_bound=radius)
    candidates = np.flatnonzero(np.isfinite(near))
    if not candidates.size:
        return inside
    lists = tree.query_ball_point(points[candidates], r=radius, workers=1)
    counts = np.fromiter((len(x) for x in lists), np.int64, len(lists))
    pi = np.repeat(candidates, counts)
    tj = np.fromiter((j for x in lists for j in x), np.int64, int(counts.sum()))
    edges = np.stack([p[tj, 1] - p[tj, 0], p[tj, 2] - p[tj, 0], p[tj, 3] - p[tj, 0]], axis=2)
    ok = np.abs(np.linalg.det(edges)) > 0
    lam = np.zeros((len(tj), 3))
    lam[ok] = np.linalg.solve(edges[ok], (points[pi[ok]] - p[tj[ok], 0])[:, :, None])[:, :, 0]
    hit = ok & (lam > eps).all(axis=1) & (lam.sum(axis=1) < 1 - eps)
    inside[np.unique(pi[hit])] = True
    return inside


@dataclass(frozen=True)
class PoseQuality:
    """Quality figures of one deformed pose (lengths mm, angles deg, volume changes relative)."""

    n_inverted: int
    n_degenerate: int
    scaled_jacobian_min: float
    scaled_jacobian_p1: float
    share_sj_below_threshold: float
    min_dihedral_deg: float
    soft_nodes_inside_bone: int
    soft_volume_change: float
    bone_rigidity_error_mm: float
    label_volume_change: Mapping[str, float]

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)


def assess_pose(
    rest: FEModel,
    deformed_mm: np.ndarray,
    segmentation: Segmentation,
    transforms: SegmentTransforms,
    *,
    sj_threshold: float = 0.2,
) -> PoseQuality:
    """Compare the deformed node positions (N, 3) of ``rest`` with the rest pose."""
    posed = rest.with_nodes(deformed_mm)
    after = assess(posed, sj_threshold=sj_threshold)
    bone = segmentation.node_is_bone
    ordered = transforms.reorder(segmentation.segments)
    expected = ordered.apply(segmentation.node_segment[bone], rest.nodes_mm[bone])
    rigidity = float(np.abs(posed.nodes_mm[bone] - expected).max()) if bone.any() else 0.0
    bone_tets = bone[rest.tets].all(axis=1)
    soft_nodes = np.flatnonzero(~bone)
    inside = points_in_tets(posed.nodes_mm[soft_nodes], posed.nodes_mm, rest.tets[bone_tets])
    soft_tets = ~bone_tets
    v0, v1 = rest.volumes_mm3[soft_tets].sum(), posed.volumes_mm3[soft_tets].sum()
    b, a = label_volumes(rest), after.label_volumes_mm3  # the rest's element volumes are cached
    return PoseQuality(
        n_inverted=after.n_inverted,
        n_degenerate=after.n_degenerate,
        scaled_jacobian_min=after.scaled_jacobian["min"],
        scaled_jacobian_p1=after.scaled_jacobian["p1"],
        share_sj_below_threshold=after.share_sj_below_threshold,
        min_dihedral_deg=after.min_dihedral_deg,
        soft_nodes_inside_bone=int(inside.sum()),
        soft_volume_change=float(v1 / v0 - 1.0) if v0 else 0.0,
        bone_rigidity_error_mm=rigidity,
        label_volume_change={k: (a[k] / b[k] - 1.0 if b[k] else 0.0) for k in b},
    )
