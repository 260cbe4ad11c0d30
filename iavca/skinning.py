"""Skinning: move points by a weighted blend of segment transforms.

* :func:`lbs` - linear blend skinning, the report's Eq. 4: ``v' = (sum_j w_ij T_j) v_i``.
* :func:`dqs` - dual-quaternion skinning (Kavan et al. 2008) with the same weights: it blends
  rigid motions instead of matrices, so a blend of two rotations stays a rigid motion and the
  volume loss of LBS at large angles does not occur.

Both take ``points`` (N, 3) mm, ``segments`` (N, K) indices into the transforms, ``weights``
(N, K) (>= 0, rows summing to 1) and a :class:`~iavca.transforms.SegmentTransforms`.
"""

from __future__ import annotations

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
