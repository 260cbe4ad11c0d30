"""Skinning: move points by a weighted blend of segment transforms.

* :func:`lbs` - linear blend skinning, the report's Eq. 4: ``v' = (sum_j w_ij T_j) v_i``.
* :func:`dqs` - dual-quaternion skinning (Kavan et al. 2008) with the same weights: it blends
  rigid motions instead of matrices, so a blend of two rotations stays a rigid motion and the
  volume loss of LBS at large angles does not occur.

Both take ``points`` (N, 3) mm, ``segments`` (N, K) indices into the transforms, ``weights``
(N, K) (>= 0, rows summing to 1) and a :class:`~iavca.transforms.SegmentTransforms`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .transforms import SegmentTransforms


def lbs(points: np.ndarray, segments: np.ndarray, weights: np.ndarray, transforms: SegmentTransforms) -> np.ndarray:
    """Linear blend skinning (Eq. 4). Returns (N, 3) new positions in mm."""
    w = np.asarray(weights, dtype=np.float64)
    rot = np.einsum("nk,nkij->nij", w, transforms.rotations[segments])
    trans = np.einsum("nk,nki->ni", w, transforms.translations_mm[segments])
    return np.einsum("nij,nj->ni", rot, points) + trans


def dual_quaternions(transforms: SegmentTransforms) -> tuple[np.ndarray, np.ndarray]:
    """((S, 4) real parts, (S, 4) dual parts) as (w, x, y, z) unit dual quaternions."""
    xyzw = Rotation.from_matrix(transforms.rotations).as_quat()
    real = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    t = np.column_stack([np.zeros(len(transforms)), transforms.translations_mm])
    dual = 0.5 * _qmul(t, real)
    return real, dual


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamilton product of (K, 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def dqs(points: np.ndarray, segments: np.ndarray, weights: np.ndarray, transforms: SegmentTransforms) -> np.ndarray:
    """Dual-quaternion skinning. Returns (N, 3) new positions in mm."""
    real, dual = dual_quaternions(transforms)
    w = np.asarray(weights, dtype=np.float64)
    qr = real[segments]  # (N, K, 4)
    qd = dual[segments]
    # shortest path: flip influences whose rotation lies in the other hemisphere of the first
    sign = np.where(np.einsum("nkc,nc->nk", qr, qr[:, 0]) < 0, -1.0, 1.0)
    ws = w * sign
    br = np.einsum("nk,nkc->nc", ws, qr)
    bd = np.einsum("nk,nkc->nc", ws, qd)
    norm = np.linalg.norm(br, axis=1, keepdims=True)
    c0 = br / norm
    ce = bd / norm
    w0, v0 = c0[:, :1], c0[:, 1:]
    we, ve = ce[:, :1], ce[:, 1:]
    p = np.asarray(points, dtype=np.float64)
    rotated = p + 2.0 * np.cross(v0, np.cross(v0, p) + w0 * p)
    translation = 2.0 * (w0 * ve - we * v0 + np.cross(v0, ve))
    return rotated + translation


#: The blending functions a :class:`SkinningPlan` can use.
BLENDS = {"lbs": lbs, "dqs": dqs}


@dataclass(frozen=True, eq=False)
class _Group:
    index: np.ndarray  # (k,) point indices
    first: int  # segment of weight 1 - w
    second: int  # segment of weight w (== first for rigid points)
    w: np.ndarray  # (k, 1) weight of ``second``
    points: np.ndarray  # (k, 3) rest positions


@dataclass(frozen=True, eq=False)
class SkinningPlan:
    """Points grouped by their pair of segments, so that a frame costs two small matrix
    products per group instead of a gather of one matrix per point.

    Build it once (``fit``) from rest ``points`` (N, 3), ``segments`` (N, 2) and ``weights``
    (N, 2); :meth:`apply` then moves the points for each frame. Rigid points (first weight 1)
    move by their segment's transform exactly.
    """

    n: int
    groups: tuple[_Group, ...]

    @classmethod
    def build(cls, points: np.ndarray, segments: np.ndarray, weights: np.ndarray, *, rows: np.ndarray | None = None, n_rows: int | None = None) -> SkinningPlan:
        """``rows`` (N,): where each point goes in the (``n_rows``, 3) output of :meth:`apply`
        (default: row i for point i)."""
        points = np.asarray(points, dtype=np.float64)
        rows = np.arange(len(points)) if rows is None else np.asarray(rows)
        rigid = weights[:, 0] == 1.0
        second = np.where(rigid, segments[:, 0], segments[:, 1])
        keys = np.column_stack([segments[:, 0], second])
        pairs, inverse = np.unique(keys, axis=0, return_inverse=True)
        order = np.argsort(inverse.ravel(), kind="stable")
        bounds = np.searchsorted(inverse.ravel()[order], np.arange(len(pairs) + 1))
        groups = []
        for k, (a, b) in enumerate(pairs.tolist()):
            idx = order[bounds[k] : bounds[k + 1]]
            w = np.where(rigid[idx], 0.0, weights[idx, 1])[:, None]
            groups.append(_Group(rows[idx], int(a), int(b), w, points[idx].copy()))
        return cls(len(points) if n_rows is None else n_rows, tuple(groups))

    def apply(self, transforms: SegmentTransforms, method: str = "lbs", out: np.ndarray | None = None) -> np.ndarray:
        """Skinned positions for this frame's ``transforms``, written into the plan's rows of
        ``out`` (a new (n_rows, 3) array if not given; other rows are left as they are)."""
        rot, trans = transforms.rotations, transforms.translations_mm
        out = np.empty((self.n, 3)) if out is None else out
        for g in self.groups:
            first = g.points @ rot[g.first].T + trans[g.first]
            if g.first == g.second:
                out[g.index] = first
            elif method == "lbs":
                second = g.points @ rot[g.second].T + trans[g.second]
                out[g.index] = first + g.w * (second - first)
            else:
                k = len(g.index)
                pair = np.broadcast_to(np.array([g.first, g.second]), (k, 2))
                out[g.index] = BLENDS[method](g.points, pair, np.hstack([1.0 - g.w, g.w]), transforms)
        return out
