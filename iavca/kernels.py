"""Compiled per-element loops (numba) for what runs on every element of every frame.

A numpy expression over 800,000 tets makes a temporary array for each operation and goes
through memory a dozen times; these loops read each element's corners once. They are compiled
on first use and cached next to this file (``cache=True``), so a new process loads them in a
fraction of a second. Callers pass contiguous float64 coordinates and int64 indices (the
wrappers in :mod:`iavca.quality` do the conversion); the formulas are the ones documented
there.
"""

from __future__ import annotations

import numba
import numpy as np

_SQRT2 = np.sqrt(2.0)
_TINY = np.finfo(np.float64).tiny


@numba.njit(cache=True, nogil=True)
def volumes_and_sj(nodes: np.ndarray, tets: np.ndarray, which: np.ndarray, volumes: np.ndarray, sj: np.ndarray) -> int:  # pragma: no cover - compiled
    """For each k, element ``t = which[k]`` of ``tets`` (M, 4) on ``nodes`` (N, 3): its signed
    volume ``volumes[k]`` (units of ``nodes`` cubed) and Verdict scaled Jacobian ``sj[k]``.
    Returns -1, or the first k whose element or node index is out of range (then stops)."""
    n, m = nodes.shape[0], tets.shape[0]
    for k in range(which.size):
        t = which[k]
        if t < 0 or t >= m:
            return k
        a, b, c, d = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
        if min(a, b, c, d) < 0 or max(a, b, c, d) >= n:
            return k
        e0x, e0y, e0z = nodes[b, 0] - nodes[a, 0], nodes[b, 1] - nodes[a, 1], nodes[b, 2] - nodes[a, 2]
        e1x, e1y, e1z = nodes[c, 0] - nodes[b, 0], nodes[c, 1] - nodes[b, 1], nodes[c, 2] - nodes[b, 2]
        e2x, e2y, e2z = nodes[a, 0] - nodes[c, 0], nodes[a, 1] - nodes[c, 1], nodes[a, 2] - nodes[c, 2]
        e3x, e3y, e3z = nodes[d, 0] - nodes[a, 0], nodes[d, 1] - nodes[a, 1], nodes[d, 2] - nodes[a, 2]
        e4x, e4y, e4z = nodes[d, 0] - nodes[b, 0], nodes[d, 1] - nodes[b, 1], nodes[d, 2] - nodes[b, 2]
        e5x, e5y, e5z = nodes[d, 0] - nodes[c, 0], nodes[d, 1] - nodes[c, 1], nodes[d, 2] - nodes[c, 2]
        # det(e3, e2, e0) = det(p1 - p0, p2 - p0, p3 - p0) = 6 V
        jac = e3x * (e2y * e0z - e2z * e0y) + e3y * (e2z * e0x - e2x * e0z) + e3z * (e2x * e0y - e2y * e0x)
        l0 = e0x * e0x + e0y * e0y + e0z * e0z
        l1 = e1x * e1x + e1y * e1y + e1z * e1z
        l2 = e2x * e2x + e2y * e2y + e2z * e2z
        l3 = e3x * e3x + e3y * e3y + e3z * e3z
        l4 = e4x * e4x + e4y * e4y + e4z * e4z
        l5 = e5x * e5x + e5y * e5y + e5z * e5z
        corner = max(l0 * l2 * l3, l0 * l1 * l4, l1 * l2 * l5, l3 * l4 * l5)
        length = max(np.sqrt(corner), abs(jac))
        volumes[k] = jac / 6.0
        sj[k] = _SQRT2 * jac / length if length > _TINY else 0.0
    return -1


@numba.njit(cache=True, nogil=True)
def rigid_deviations(points: np.ndarray, rest: np.ndarray, segment: np.ndarray, rotations: np.ndarray, translations: np.ndarray, which: np.ndarray,
                     out: np.ndarray) -> None:  # pragma: no cover - compiled
    """For each k, node ``i = which[k]``: ``out[k]``, the largest coordinate difference between
    ``points[i]`` (N, 3) and ``rest[i]`` (N, 3) moved by the rigid transform of its segment
    ``segment[i]`` (rotations (S, 3, 3), translations (S, 3)); NaN if a coordinate is NaN."""
    for k in range(which.size):
        i = which[k]
        s = segment[i]
        largest = 0.0
        for r in range(3):
            moved = rotations[s, r, 0] * rest[i, 0] + rotations[s, r, 1] * rest[i, 1] + rotations[s, r, 2] * rest[i, 2] + translations[s, r]
            d = abs(points[i, r] - moved)
            if np.isnan(d):
                largest = d
                break
            largest = max(largest, d)
        out[k] = largest


@numba.njit(cache=True, nogil=True)
def changed_elements(tets: np.ndarray, rigid: np.ndarray, element_segment: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out[t]`` (M,) bool: element ``t`` of ``tets`` (M, 4) may not keep its rest shape, i.e. its
    nodes do not all belong to one segment (``element_segment[t] < 0``) or one of them does not
    move rigidly with it (``rigid`` (N,) bool false)."""
    for t in range(tets.shape[0]):
        out[t] = element_segment[t] < 0 or not (rigid[tets[t, 0]] and rigid[tets[t, 1]] and rigid[tets[t, 2]] and rigid[tets[t, 3]])


@numba.njit(cache=True, nogil=True)
def classify_points(points: np.ndarray, low: np.ndarray, cell_mm: float, shape: np.ndarray, cell_start: np.ndarray, cell_tets: np.ndarray,
                    inverse: np.ndarray, origin: np.ndarray, valid: np.ndarray, eps: float, touch: float, inside: np.ndarray,
                    touching: np.ndarray) -> None:  # pragma: no cover - compiled
    """For each point (K, 3), against the tets listed in its cell of a uniform grid (origin
    ``low`` (3,), cubic cells of ``cell_mm``, ``shape`` (3,) cells; the tets of flat cell ``c``
    are ``cell_tets[cell_start[c]:cell_start[c + 1]]``): ``inside[k]`` if every barycentric
    coordinate in one of them is above ``eps``, ``touching[k]`` if all are above ``-touch``
    (tet ``j``'s coordinates are ``inverse[j] @ (p - origin[j])`` and one minus their sum;
    tets not ``valid`` are skipped). Points outside the grid are clipped to its border cells."""
    for k in range(points.shape[0]):
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        cx = min(max(int(np.floor((px - low[0]) / cell_mm)), 0), shape[0] - 1)
        cy = min(max(int(np.floor((py - low[1]) / cell_mm)), 0), shape[1] - 1)
        cz = min(max(int(np.floor((pz - low[2]) / cell_mm)), 0), shape[2] - 1)
        cell = (cz * shape[1] + cy) * shape[0] + cx
        hit, close = False, False
        for q in range(cell_start[cell], cell_start[cell + 1]):
            j = cell_tets[q]
            if not valid[j]:
                continue
            dx, dy, dz = px - origin[j, 0], py - origin[j, 1], pz - origin[j, 2]
            l0 = inverse[j, 0, 0] * dx + inverse[j, 0, 1] * dy + inverse[j, 0, 2] * dz
            l1 = inverse[j, 1, 0] * dx + inverse[j, 1, 1] * dy + inverse[j, 1, 2] * dz
            l2 = inverse[j, 2, 0] * dx + inverse[j, 2, 1] * dy + inverse[j, 2, 2] * dz
            total = l0 + l1 + l2
            if l0 > eps and l1 > eps and l2 > eps and total < 1.0 - eps:
                hit = True
                close = True
                break
            if l0 > -touch and l1 > -touch and l2 > -touch and total < 1.0 + touch:
                close = True
        inside[k] = hit
        touching[k] = close


@numba.njit(cache=True, nogil=True)
def within_sphere(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:  # pragma: no cover - compiled
    """(K,) int64 indices, ascending, of the ``points`` (P, 3) closer than ``radius`` to ``centre`` (3,)."""
    out = np.empty(points.shape[0], np.int64)
    n = 0
    r2 = radius * radius
    for k in range(points.shape[0]):
        dx, dy, dz = points[k, 0] - centre[0], points[k, 1] - centre[1], points[k, 2] - centre[2]
        if dx * dx + dy * dy + dz * dz < r2:
            out[n] = k
            n += 1
    return out[:n].copy()
