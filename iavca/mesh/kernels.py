"""Compiled loops (numba) for what touches every element or node of a body: each frame's
volumes, scaled Jacobians, dihedral angles, rigid deviations and point-in-tet tests, skinning's
blended points, and the set-up's face counts, node adjacencies and point-to-polyline distances.

A numpy expression over 800,000 tets makes a temporary array for each operation and goes
through memory a dozen times; these loops read each element's corners once. They are compiled
on first use and cached (``cache=True``: next to this file, or in numba's user cache directory
where that is not writable), so a new process loads them in a fraction of a second. Callers
pass contiguous float64 coordinates and int64 indices (the wrappers in :mod:`iavca.mesh.quality`,
:mod:`iavca.repositioning.pose_quality`, :mod:`iavca.mesh.model`, :mod:`iavca.deform.skinning`,
:mod:`iavca.anatomy.parts`,
:mod:`iavca.mesh.smoothing` and :mod:`iavca.mesh.overlap` convert and check them); the formulas are the
ones documented there.
"""

from __future__ import annotations

import numba
import numpy as np

_SQRT2 = np.sqrt(2.0)
#: The polar iteration stops once |X - X^-T|^2 is below this share of |X|^2: X is a rotation
#: to ~1e-12 (the Newton step would change it by less).
ORTHOGONAL_GAP = 1e-24
_TINY = np.finfo(np.float64).tiny


@numba.njit(cache=True, nogil=True)
def _jacobian_and_sj(
    x0: float,
    y0: float,
    z0: float,
    x1: float,
    y1: float,
    z1: float,
    x2: float,
    y2: float,
    z2: float,
    x3: float,
    y3: float,
    z3: float,
) -> tuple[float, float]:  # pragma: no cover - compiled
    """(``det(p1 - p0, p2 - p0, p3 - p0)``, Verdict scaled Jacobian) of the tet with corners
    ``pk = (xk, yk, zk)``: the Jacobian over the largest product of the three edge lengths at
    a corner, times sqrt(2); 0 for a collapsed tet. (Scalars, not an array: the callers' loops
    stay free of copies.)"""
    e0x, e0y, e0z = x1 - x0, y1 - y0, z1 - z0
    e1x, e1y, e1z = x2 - x1, y2 - y1, z2 - z1
    e2x, e2y, e2z = x0 - x2, y0 - y2, z0 - z2
    e3x, e3y, e3z = x3 - x0, y3 - y0, z3 - z0
    e4x, e4y, e4z = x3 - x1, y3 - y1, z3 - z1
    e5x, e5y, e5z = x3 - x2, y3 - y2, z3 - z2
    # det(e3, e2, e0) = det(p1 - p0, p2 - p0, p3 - p0)
    jac = e3x * (e2y * e0z - e2z * e0y) + e3y * (e2z * e0x - e2x * e0z) + e3z * (e2x * e0y - e2y * e0x)
    l0 = e0x * e0x + e0y * e0y + e0z * e0z
    l1 = e1x * e1x + e1y * e1y + e1z * e1z
    l2 = e2x * e2x + e2y * e2y + e2z * e2z
    l3 = e3x * e3x + e3y * e3y + e3z * e3z
    l4 = e4x * e4x + e4y * e4y + e4z * e4z
    l5 = e5x * e5x + e5y * e5y + e5z * e5z
    length = max(np.sqrt(max(l0 * l2 * l3, l0 * l1 * l4, l1 * l2 * l5, l3 * l4 * l5)), abs(jac))
    return jac, (_SQRT2 * jac / length if length > _TINY else 0.0)


@numba.njit(cache=True, nogil=True)
def volumes_and_sj(
    nodes: np.ndarray, tets: np.ndarray, which: np.ndarray, volumes: np.ndarray, sj: np.ndarray
) -> int:  # pragma: no cover - compiled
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
        jac, sj[k] = _jacobian_and_sj(
            nodes[a, 0],
            nodes[a, 1],
            nodes[a, 2],
            nodes[b, 0],
            nodes[b, 1],
            nodes[b, 2],
            nodes[c, 0],
            nodes[c, 1],
            nodes[c, 2],
            nodes[d, 0],
            nodes[d, 1],
            nodes[d, 2],
        )
        volumes[k] = jac / 6.0  # jac = det(p1 - p0, p2 - p0, p3 - p0) = 6 V
    return -1


@numba.njit(cache=True, nogil=True)
def rigid_deviations(
    points: np.ndarray,
    rest: np.ndarray,
    segment: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
    which: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """For each k, node ``i = which[k]``: ``out[k]``, the largest coordinate difference between
    ``points[i]`` (N, 3) and ``rest[i]`` (N, 3) moved by the rigid transform of its segment
    ``segment[i]`` (rotations (S, 3, 3), translations (S, 3)); NaN if a coordinate is NaN."""
    for k in range(which.size):
        i = which[k]
        s = segment[i]
        largest = 0.0
        for r in range(3):
            moved = (
                rotations[s, r, 0] * rest[i, 0]
                + rotations[s, r, 1] * rest[i, 1]
                + rotations[s, r, 2] * rest[i, 2]
                + translations[s, r]
            )
            d = abs(points[i, r] - moved)
            if np.isnan(d):
                largest = d
                break
            largest = max(largest, d)
        out[k] = largest


@numba.njit(cache=True, nogil=True)
def changed_elements(
    tets: np.ndarray, rigid: np.ndarray, element_segment: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``out[t]`` (M,) bool: element ``t`` of ``tets`` (M, 4) may not keep its rest shape, i.e. its
    nodes do not all belong to one segment (``element_segment[t] < 0``) or one of them does not
    move rigidly with it (``rigid`` (N,) bool false)."""
    for t in range(tets.shape[0]):
        out[t] = element_segment[t] < 0 or not (
            rigid[tets[t, 0]] and rigid[tets[t, 1]] and rigid[tets[t, 2]] and rigid[tets[t, 3]]
        )


@numba.njit(cache=True, nogil=True)
def classify_points(
    points: np.ndarray,
    low: np.ndarray,
    cell_mm: float,
    shape: np.ndarray,
    cell_start: np.ndarray,
    cell_tets: np.ndarray,
    inverse: np.ndarray,
    origin: np.ndarray,
    valid: np.ndarray,
    eps: float,
    touch: float,
    inside: np.ndarray,
    touching: np.ndarray,
) -> None:  # pragma: no cover - compiled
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
def points_strictly_in_tets(
    points: np.ndarray,
    nodes: np.ndarray,
    tets: np.ndarray,
    low: np.ndarray,
    cell_mm: float,
    shape: np.ndarray,
    cell_start: np.ndarray,
    cell_points: np.ndarray,
    eps: float,
    inside: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Marks ``inside[k]`` for each point (K, 3) that lies inside one of the ``tets`` (M, 4) over
    ``nodes`` (N, 3) by more than ``eps`` in every barycentric coordinate. The points, not the
    tets, are binned (a uniform grid from ``low`` (3,), cubic cells of ``cell_mm``, ``shape``
    (3,) cells; the points of flat cell ``c`` are ``cell_points[cell_start[c]:cell_start[c + 1]]``),
    and every tet tests the points in the cells its bounding box overlaps: few points against
    all tets costs one pass over the tets. Collapsed tets are skipped."""
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for j in range(tets.shape[0]):
        a, b, c, d = tets[j, 0], tets[j, 1], tets[j, 2], tets[j, 3]
        empty = False
        for ax in range(3):
            mn = min(nodes[a, ax], nodes[b, ax], nodes[c, ax], nodes[d, ax])
            mx = max(nodes[a, ax], nodes[b, ax], nodes[c, ax], nodes[d, ax])
            lo[ax] = max(int(np.floor((mn - low[ax]) / cell_mm)), 0)
            hi[ax] = min(int(np.floor((mx - low[ax]) / cell_mm)), shape[ax] - 1)
            if lo[ax] > hi[ax]:
                empty = True
        if empty:
            continue
        count = 0
        for cz in range(lo[2], hi[2] + 1):
            for cy in range(lo[1], hi[1] + 1):
                for cx in range(lo[0], hi[0] + 1):
                    cell = (cz * shape[1] + cy) * shape[0] + cx
                    count += cell_start[cell + 1] - cell_start[cell]
        if count == 0:
            continue
        ox, oy, oz = nodes[a, 0], nodes[a, 1], nodes[a, 2]
        m00, m10, m20 = nodes[b, 0] - ox, nodes[b, 1] - oy, nodes[b, 2] - oz
        m01, m11, m21 = nodes[c, 0] - ox, nodes[c, 1] - oy, nodes[c, 2] - oz
        m02, m12, m22 = nodes[d, 0] - ox, nodes[d, 1] - oy, nodes[d, 2] - oz
        det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
        if det == 0.0:
            continue
        r = 1.0 / det  # the inverse of the edge matrix, rows: barycentric coordinates of corners b, c, d
        i00, i01, i02 = (m11 * m22 - m12 * m21) * r, (m02 * m21 - m01 * m22) * r, (m01 * m12 - m02 * m11) * r
        i10, i11, i12 = (m12 * m20 - m10 * m22) * r, (m00 * m22 - m02 * m20) * r, (m02 * m10 - m00 * m12) * r
        i20, i21, i22 = (m10 * m21 - m11 * m20) * r, (m01 * m20 - m00 * m21) * r, (m00 * m11 - m01 * m10) * r
        for cz in range(lo[2], hi[2] + 1):
            for cy in range(lo[1], hi[1] + 1):
                for cx in range(lo[0], hi[0] + 1):
                    cell = (cz * shape[1] + cy) * shape[0] + cx
                    for q in range(cell_start[cell], cell_start[cell + 1]):
                        k = cell_points[q]
                        if inside[k]:
                            continue
                        dx, dy, dz = points[k, 0] - ox, points[k, 1] - oy, points[k, 2] - oz
                        l1 = i00 * dx + i01 * dy + i02 * dz
                        l2 = i10 * dx + i11 * dy + i12 * dz
                        l3 = i20 * dx + i21 * dy + i22 * dz
                        if l1 > eps and l2 > eps and l3 > eps and l1 + l2 + l3 < 1.0 - eps:
                            inside[k] = True


@numba.njit(cache=True, nogil=True)
def untangling_energy(
    nodes: np.ndarray, tets: np.ndarray, d: np.ndarray, delta: float, grad: np.ndarray
) -> float:  # pragma: no cover - compiled
    """The summed distortion of :mod:`iavca.mesh.untangling` and its gradient: for each element
    ``e`` of ``tets`` (4, E) over ``nodes`` (U, 3), ``S = sum_k x_k d[e, k, :]`` (``d`` (E, 4, 3)
    the rest shape functions' gradients), ``sigma = det S``, ``h = (sigma + sqrt(sigma^2 +
    4 delta^2)) / 2`` (written without cancellation for negative ``sigma``) and the distortion
    ``|S|^2 / (3 h^(2/3))``. Returns the sum and writes its gradient with respect to the node
    positions into ``grad`` (U, 3), which it zeroes first."""
    grad[:] = 0.0
    total = 0.0
    four_d2 = 4.0 * delta * delta
    for e in range(tets.shape[1]):
        n0, n1, n2, n3 = tets[0, e], tets[1, e], tets[2, e], tets[3, e]
        # S = sum_k x_k (x) d_k, row i = coordinate i, column j = gradient component j
        s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = 0.0
        for k, n in ((0, n0), (1, n1), (2, n2), (3, n3)):
            x, y, z = nodes[n, 0], nodes[n, 1], nodes[n, 2]
            d0, d1, d2 = d[e, k, 0], d[e, k, 1], d[e, k, 2]
            s00 += x * d0
            s01 += x * d1
            s02 += x * d2
            s10 += y * d0
            s11 += y * d1
            s12 += y * d2
            s20 += z * d0
            s21 += z * d1
            s22 += z * d2
        c00, c01, c02 = s11 * s22 - s12 * s21, s12 * s20 - s10 * s22, s10 * s21 - s11 * s20
        c10, c11, c12 = s02 * s21 - s01 * s22, s00 * s22 - s02 * s20, s01 * s20 - s00 * s21
        c20, c21, c22 = s01 * s12 - s02 * s11, s02 * s10 - s00 * s12, s00 * s11 - s01 * s10
        sigma = s00 * c00 + s01 * c01 + s02 * c02
        root = np.sqrt(sigma * sigma + four_d2)
        h = 0.5 * (sigma + root) if sigma >= 0.0 else 0.5 * four_d2 / (root - sigma)
        norm2 = (
            s00 * s00 + s01 * s01 + s02 * s02 + s10 * s10 + s11 * s11 + s12 * s12 + s20 * s20 + s21 * s21 + s22 * s22
        )
        c = np.cbrt(h)
        h23 = c * c
        total += norm2 / (3.0 * h23)
        a = 2.0 / (3.0 * h23)
        b = (2.0 / 9.0) * norm2 / (h23 * root)  # dh/dsigma = h / root
        g00, g01, g02 = a * s00 - b * c00, a * s01 - b * c01, a * s02 - b * c02
        g10, g11, g12 = a * s10 - b * c10, a * s11 - b * c11, a * s12 - b * c12
        g20, g21, g22 = a * s20 - b * c20, a * s21 - b * c21, a * s22 - b * c22
        for k, n in ((0, n0), (1, n1), (2, n2), (3, n3)):
            d0, d1, d2 = d[e, k, 0], d[e, k, 1], d[e, k, 2]
            grad[n, 0] += g00 * d0 + g01 * d1 + g02 * d2
            grad[n, 1] += g10 * d0 + g11 * d1 + g12 * d2
            grad[n, 2] += g20 * d0 + g21 * d1 + g22 * d2
    return total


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


@numba.njit(cache=True, nogil=True)
def within_box(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """(K,) int64 indices, ascending, of the ``points`` (P, 3) with ``low <= p <= high`` ((3,) each)."""
    out = np.empty(points.shape[0], np.int64)
    n = 0
    for k in range(points.shape[0]):
        if (
            low[0] <= points[k, 0] <= high[0]
            and low[1] <= points[k, 1] <= high[1]
            and low[2] <= points[k, 2] <= high[2]
        ):
            out[n] = k
            n += 1
    return out[:n].copy()


@numba.njit(cache=True, nogil=True)
def face_keys(tets: np.ndarray, n_nodes: int, faces: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """(4M,) int64 key of face ``4 t + f`` of tet ``t`` of ``tets`` (M, 4), whose corners are
    ``faces[f]`` ((4, 3) corner numbers): its node indices sorted, ``(a n + b) n + c`` (equal
    for the same three nodes in any order; ``n_nodes ** 3`` must fit an int64)."""
    m = tets.shape[0]
    keys = np.empty(4 * m, np.int64)
    for t in range(m):
        for f in range(4):
            a, b, c = tets[t, faces[f, 0]], tets[t, faces[f, 1]], tets[t, faces[f, 2]]
            if a > b:
                a, b = b, a
            if b > c:
                b, c = c, b
            if a > b:
                a, b = b, a
            keys[4 * t + f] = (a * n_nodes + b) * n_nodes + c
    return keys


@numba.njit(cache=True, nogil=True)
def run_lengths(keys: np.ndarray, order: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """(K,) for each of ``keys`` (K,), how many keys equal it (``order``: an argsort of ``keys``)."""
    k = keys.size
    counts = np.empty(k, np.int64)
    start = 0
    for q in range(1, k + 1):
        if q == k or keys[order[q]] != keys[order[start]]:
            for r in range(start, q):
                counts[order[r]] = q - start
            start = q
    return counts


@numba.njit(cache=True, nogil=True)
def polyline_distance(
    points: np.ndarray, line: np.ndarray, distance: np.ndarray, arc: np.ndarray
) -> None:  # pragma: no cover - compiled
    """For each point (K, 3): ``distance[k]``, its distance from the polyline ``line`` (L, 3),
    and ``arc[k]``, the arc length along the line of the closest point (the first segment's
    on a tie)."""
    for k in range(points.shape[0]):
        best, where, start = np.inf, 0.0, 0.0
        for s in range(line.shape[0] - 1):
            dx, dy, dz = line[s + 1, 0] - line[s, 0], line[s + 1, 1] - line[s, 1], line[s + 1, 2] - line[s, 2]
            length2 = dx * dx + dy * dy + dz * dz
            length = np.sqrt(length2)
            px, py, pz = points[k, 0] - line[s, 0], points[k, 1] - line[s, 1], points[k, 2] - line[s, 2]
            t = min(max((px * dx + py * dy + pz * dz) / length2, 0.0), 1.0)
            ex, ey, ez = px - t * dx, py - t * dy, pz - t * dz
            d = np.sqrt(ex * ex + ey * ey + ez * ez)
            if d < best:
                best, where = d, start + t * length
            start += length
        distance[k] = best
        arc[k] = where


@numba.njit(cache=True, nogil=True)
def mean_edge_lengths(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """(N,) for each node of ``nodes`` (N, 3), the mean over the tets of ``tets`` (M, 4) around
    it of their mean edge length (0 for a node in none)."""
    total = np.zeros(nodes.shape[0])
    count = np.zeros(nodes.shape[0], np.int64)
    for t in range(tets.shape[0]):
        mean = 0.0
        for i in range(3):
            for j in range(i + 1, 4):
                a, b = tets[t, i], tets[t, j]
                dx, dy, dz = nodes[a, 0] - nodes[b, 0], nodes[a, 1] - nodes[b, 1], nodes[a, 2] - nodes[b, 2]
                mean += np.sqrt(dx * dx + dy * dy + dz * dz)
        mean /= 6.0
        for i in range(4):
            total[tets[t, i]] += mean
            count[tets[t, i]] += 1
    for n in range(nodes.shape[0]):
        total[n] = total[n] / count[n] if count[n] else 0.0
    return total


@numba.njit(cache=True, nogil=True)
def min_max_dihedrals(
    nodes: np.ndarray,
    tets: np.ndarray,
    which: np.ndarray,
    faces: np.ndarray,
    opposite: np.ndarray,
    smallest: np.ndarray,
    largest: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """For each k, element ``t = which[k]`` of ``tets`` (M, 4) on ``nodes`` (N, 3): its smallest
    and largest dihedral angle (rad), ``pi`` minus the angle between the outward normals of the
    faces opposite corners ``opposite[e]`` ((6, 2)) at each edge e (``faces`` (4, 3): face k's
    corners, opposite corner k, :data:`iavca.mesh.topology.OPPOSITE_FACES`); 0 and pi if a face has no
    area (as :func:`iavca.mesh.quality.min_max_dihedral`)."""
    normal, p = np.empty((4, 3)), np.empty((4, 3))
    for k in range(which.size):
        t = which[k]
        for i in range(4):
            for a in range(3):
                p[i, a] = nodes[tets[t, i], a]
        # outward normals (positive orientation) of the faces opposite corners 0..3: (u x v)
        for f in range(4):
            o, i, j = faces[f, 0], faces[f, 1], faces[f, 2]
            ux, uy, uz = p[i, 0] - p[o, 0], p[i, 1] - p[o, 1], p[i, 2] - p[o, 2]
            vx, vy, vz = p[j, 0] - p[o, 0], p[j, 1] - p[o, 1], p[j, 2] - p[o, 2]
            normal[f, 0], normal[f, 1], normal[f, 2] = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        flat = False
        for f in range(4):
            if normal[f, 0] ** 2 + normal[f, 1] ** 2 + normal[f, 2] ** 2 == 0.0:
                flat = True
        if flat:
            smallest[k], largest[k] = 0.0, np.pi
            continue
        low, high = np.inf, -np.inf
        for e in range(6):
            a, b = opposite[e, 0], opposite[e, 1]
            cx = normal[a, 1] * normal[b, 2] - normal[a, 2] * normal[b, 1]
            cy = normal[a, 2] * normal[b, 0] - normal[a, 0] * normal[b, 2]
            cz = normal[a, 0] * normal[b, 1] - normal[a, 1] * normal[b, 0]
            dot = normal[a, 0] * normal[b, 0] + normal[a, 1] * normal[b, 1] + normal[a, 2] * normal[b, 2]
            angle = np.pi - np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), dot)
            low, high = min(low, angle), max(high, angle)
        smallest[k], largest[k] = low, high


@numba.njit(cache=True, nogil=True)
def blend_linear(
    points: np.ndarray,
    segments: np.ndarray,
    weights: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
    rows: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Linear blend skinning: ``out[rows[k]] = sum_j weights[k, j] (R_s p + t_s)``, ``s =
    segments[k, j]``, for points (K, 3), influences (K, J), rotations (S, 3, 3), translations (S, 3)."""
    for k in range(points.shape[0]):
        x, y, z = 0.0, 0.0, 0.0
        for j in range(segments.shape[1]):
            s, w = segments[k, j], weights[k, j]
            if w == 0.0:
                continue
            for r in range(3):
                moved = (
                    rotations[s, r, 0] * points[k, 0]
                    + rotations[s, r, 1] * points[k, 1]
                    + rotations[s, r, 2] * points[k, 2]
                    + translations[s, r]
                )
                if r == 0:
                    x += w * moved
                elif r == 1:
                    y += w * moved
                else:
                    z += w * moved
        out[rows[k], 0], out[rows[k], 1], out[rows[k], 2] = x, y, z


@numba.njit(cache=True, nogil=True)
def blend_dual_quaternions(
    points: np.ndarray,
    segments: np.ndarray,
    weights: np.ndarray,
    real: np.ndarray,
    dual: np.ndarray,
    rows: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Dual-quaternion skinning (Kavan et al. 2008): each point (K, 3) moved by the normalized
    weighted sum of its influences' unit dual quaternions (real and dual parts (S, 4), (w, x,
    y, z)), an influence in the other hemisphere of the first one's flipped; into ``out[rows[k]]``."""
    br, bd = np.empty(4), np.empty(4)
    for k in range(points.shape[0]):
        first = segments[k, 0]
        br[:] = 0.0
        bd[:] = 0.0
        for j in range(segments.shape[1]):
            s, w = segments[k, j], weights[k, j]
            if w == 0.0:
                continue
            dot = (
                real[s, 0] * real[first, 0]
                + real[s, 1] * real[first, 1]
                + real[s, 2] * real[first, 2]
                + real[s, 3] * real[first, 3]
            )
            if dot < 0.0:
                w = -w
            for c in range(4):
                br[c] += w * real[s, c]
                bd[c] += w * dual[s, c]
        norm = np.sqrt(br[0] * br[0] + br[1] * br[1] + br[2] * br[2] + br[3] * br[3])
        w0, vx, vy, vz = br[0] / norm, br[1] / norm, br[2] / norm, br[3] / norm
        we, ex, ey, ez = bd[0] / norm, bd[1] / norm, bd[2] / norm, bd[3] / norm
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        # v x p + w0 p, then v x that: the rotation of p is p + 2 v x (v x p + w0 p)
        ax, ay, az = vy * pz - vz * py + w0 * px, vz * px - vx * pz + w0 * py, vx * py - vy * px + w0 * pz
        rx, ry, rz = px + 2.0 * (vy * az - vz * ay), py + 2.0 * (vz * ax - vx * az), pz + 2.0 * (vx * ay - vy * ax)
        # translation 2 (w0 e - we v + v x e)
        tx = 2.0 * (w0 * ex - we * vx + vy * ez - vz * ey)
        ty = 2.0 * (w0 * ey - we * vy + vz * ex - vx * ez)
        tz = 2.0 * (w0 * ez - we * vz + vx * ey - vy * ex)
        out[rows[k], 0], out[rows[k], 1], out[rows[k], 2] = rx + tx, ry + ty, rz + tz


@numba.njit(cache=True, nogil=True)
def node_elements(tets: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Node -> element adjacency of ``tets`` (M, K: tets, or triangles) as CSR ``(indptr (N + 1,),
    indices)``: the elements of node ``n`` are ``indices[indptr[n]:indptr[n + 1]]``, ascending
    (a counting sort)."""
    indptr = np.zeros(n_nodes + 1, np.int64)
    for t in range(tets.shape[0]):
        for c in range(tets.shape[1]):
            indptr[tets[t, c] + 1] += 1
    for n in range(n_nodes):
        indptr[n + 1] += indptr[n]
    fill = indptr[:-1].copy()
    indices = np.empty(tets.shape[0] * tets.shape[1], np.int64)
    for t in range(tets.shape[0]):
        for c in range(tets.shape[1]):
            n = tets[t, c]
            indices[fill[n]] = t
            fill[n] += 1
    return indptr, indices


@numba.njit(cache=True, nogil=True)
def node_neighbours(
    tets: np.ndarray, indptr: np.ndarray, indices: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Node -> node adjacency (the mesh's edges) as CSR ``(indptr (N + 1,), neighbours)``, from
    the node -> element adjacency ``indptr``, ``indices`` of :func:`node_elements`; each
    node's neighbours in the order first met, the node itself left out."""
    n_nodes = indptr.size - 1
    seen = np.full(n_nodes, -1, np.int64)
    out_ptr = np.zeros(n_nodes + 1, np.int64)
    for n in range(n_nodes):  # first pass: count
        count = 0
        for q in range(indptr[n], indptr[n + 1]):
            for c in range(4):
                m = tets[indices[q], c]
                if m != n and seen[m] != n:
                    seen[m] = n
                    count += 1
        out_ptr[n + 1] = out_ptr[n] + count
    seen[:] = -1
    out = np.empty(out_ptr[n_nodes], np.int64)
    for n in range(n_nodes):
        k = out_ptr[n]
        for q in range(indptr[n], indptr[n + 1]):
            for c in range(4):
                m = tets[indices[q], c]
                if m != n and seen[m] != n:
                    seen[m] = n
                    out[k] = m
                    k += 1
    return out_ptr, out


@numba.njit(cache=True, nogil=True)
def star_min(
    nodes: np.ndarray,
    tets: np.ndarray,
    node: np.ndarray,
    pair_tet: np.ndarray,
    starts: np.ndarray,
    position: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """For each candidate ``c``: ``out[c]``, the smallest scaled Jacobian of its star (the
    elements ``pair_tet[starts[c]:starts[c + 1]]`` of ``tets`` (M, 4)) with its node
    ``node[c]`` moved to ``position[c]`` (C, 3) and the other nodes at ``nodes`` (N, 3)."""
    p = np.empty((4, 3))
    for c in range(node.size):
        stop = starts[c + 1] if c + 1 < node.size else pair_tet.size
        worst = np.inf
        for q in range(starts[c], stop):
            t = pair_tet[q]
            for i in range(4):
                n = tets[t, i]
                for a in range(3):
                    p[i, a] = position[c, a] if n == node[c] else nodes[n, a]
            worst = min(
                worst,
                _jacobian_and_sj(
                    p[0, 0],
                    p[0, 1],
                    p[0, 2],
                    p[1, 0],
                    p[1, 1],
                    p[1, 2],
                    p[2, 0],
                    p[2, 1],
                    p[2, 2],
                    p[3, 0],
                    p[3, 1],
                    p[3, 2],
                )[1],
            )
        out[c] = worst


@numba.njit(cache=True, nogil=True)
def _det3(m: np.ndarray) -> float:  # pragma: no cover - compiled
    return (
        m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1])
        - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
        + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0])
    )


@numba.njit(cache=True, nogil=True)
def _nearest_rotation(
    f: np.ndarray, newton_steps: int, x: np.ndarray, inv_t: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``x`` (3, 3) := the rotation nearest to ``f`` (3, 3): the polar factor by ``newton_steps``
    of Higham's scaled Newton iteration ``X <- (g X + X^-T / g) / 2`` where ``det f > 0`` (not
    flat), stopping early once ``X`` is orthogonal to rounding (``ORTHOGONAL_GAP``), else the
    SVD's ``U diag(1, 1, det) V^T``; ``inv_t`` (3, 3) is scratch."""
    size = 0.0
    for i in range(3):
        for j in range(3):
            size += f[i, j] * f[i, j]
    if _det3(f) > 1e-6 * size**1.5:
        x[:, :] = f
        for _ in range(newton_steps):
            d = _det3(x)
            # the inverse transpose: the cofactor matrix over the determinant
            inv_t[0, 0] = (x[1, 1] * x[2, 2] - x[1, 2] * x[2, 1]) / d
            inv_t[0, 1] = (x[1, 2] * x[2, 0] - x[1, 0] * x[2, 2]) / d
            inv_t[0, 2] = (x[1, 0] * x[2, 1] - x[1, 1] * x[2, 0]) / d
            inv_t[1, 0] = (x[0, 2] * x[2, 1] - x[0, 1] * x[2, 2]) / d
            inv_t[1, 1] = (x[0, 0] * x[2, 2] - x[0, 2] * x[2, 0]) / d
            inv_t[1, 2] = (x[0, 1] * x[2, 0] - x[0, 0] * x[2, 1]) / d
            inv_t[2, 0] = (x[0, 1] * x[1, 2] - x[0, 2] * x[1, 1]) / d
            inv_t[2, 1] = (x[0, 2] * x[1, 0] - x[0, 0] * x[1, 2]) / d
            inv_t[2, 2] = (x[0, 0] * x[1, 1] - x[0, 1] * x[1, 0]) / d
            nx, ni, gap = 0.0, 0.0, 0.0
            for i in range(3):
                for j in range(3):
                    nx += x[i, j] * x[i, j]
                    ni += inv_t[i, j] * inv_t[i, j]
                    gap += (x[i, j] - inv_t[i, j]) ** 2
            if gap <= ORTHOGONAL_GAP * nx:  # x is a rotation already (X^-T = X): a rigidly moved element
                break
            g = np.sqrt(np.sqrt(ni / nx))
            for i in range(3):
                for j in range(3):
                    x[i, j] = 0.5 * (g * x[i, j] + inv_t[i, j] / g)
        return
    u, _, vt = np.linalg.svd(f)
    if _det3(u @ vt) < 0.0:
        for i in range(3):
            u[i, 2] = -u[i, 2]
    x[:, :] = u @ vt


@numba.njit(cache=True, nogil=True)
def nearest_rotations(f: np.ndarray, newton_steps: int, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out[e]`` (E, 3, 3) := the rotation nearest to ``f[e]`` (:func:`_nearest_rotation`)."""
    x = np.empty((3, 3))
    inv_t = np.empty((3, 3))
    for e in range(f.shape[0]):
        _nearest_rotation(f[e], newton_steps, x, inv_t)
        out[e] = x


@numba.njit(cache=True, nogil=True)
def arap_corner_terms(
    nodes: np.ndarray, tets: np.ndarray, grads: np.ndarray, volumes: np.ndarray, newton_steps: int, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Each element's as-rigid-as-possible right-hand side (:mod:`iavca.repositioning.relaxation`):
    ``out[e, a] = V_e R_e grad(phi_a)`` (E, 4, 3), R_e the rotation nearest to the deformation
    gradient ``F_e = sum_a x_a grad(phi_a)^T`` (:func:`_nearest_rotation`). (Serial: numba's
    thread pool would slow the batch's two single-threaded workers and is not safe across the
    motions' forked workers.)"""
    f = np.empty((3, 3))
    x = np.empty((3, 3))
    inv_t = np.empty((3, 3))
    for e in range(tets.shape[0]):
        for i in range(3):
            for j in range(3):
                s = 0.0
                for a in range(4):
                    s += nodes[tets[e, a], i] * grads[e, a, j]
                f[i, j] = s
        _nearest_rotation(f, newton_steps, x, inv_t)
        for a in range(4):
            for i in range(3):
                s = 0.0
                for j in range(3):
                    s += x[i, j] * grads[e, a, j]
                out[e, a, i] = volumes[e] * s


@numba.njit(cache=True, nogil=True)
def min_altitudes(
    nodes: np.ndarray, tets: np.ndarray, which: np.ndarray, faces: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """For each k, element ``t = which[k]`` of ``tets`` (M, 4) on ``nodes`` (N, 3): its smallest
    altitude ``out[k]``, 3 |V| over its largest face area (0 for a flat element). ``faces`` (4, 3)
    names each face's corners (:data:`iavca.mesh.topology.OPPOSITE_FACES`); the largest face is
    found by squared areas, one square root per element."""
    for k in range(which.size):
        t = which[k]
        a, b, c, d = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
        ux, uy, uz = nodes[b, 0] - nodes[a, 0], nodes[b, 1] - nodes[a, 1], nodes[b, 2] - nodes[a, 2]
        vx, vy, vz = nodes[c, 0] - nodes[a, 0], nodes[c, 1] - nodes[a, 1], nodes[c, 2] - nodes[a, 2]
        wx, wy, wz = nodes[d, 0] - nodes[a, 0], nodes[d, 1] - nodes[a, 1], nodes[d, 2] - nodes[a, 2]
        volume6 = abs(ux * (vy * wz - vz * wy) + uy * (vz * wx - vx * wz) + uz * (vx * wy - vy * wx))
        largest = 0.0
        for f in range(4):
            o, i, j = tets[t, faces[f, 0]], tets[t, faces[f, 1]], tets[t, faces[f, 2]]
            ax, ay, az = nodes[i, 0] - nodes[o, 0], nodes[i, 1] - nodes[o, 1], nodes[i, 2] - nodes[o, 2]
            bx, by, bz = nodes[j, 0] - nodes[o, 0], nodes[j, 1] - nodes[o, 1], nodes[j, 2] - nodes[o, 2]
            cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            largest = max(largest, cx * cx + cy * cy + cz * cz)
        out[k] = volume6 / np.sqrt(largest) if largest > _TINY else 0.0


@numba.njit(cache=True, nogil=True)
def unit_lower_path_solve(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    parent: np.ndarray,
    start: int,
    work: np.ndarray,
    path: np.ndarray,
    values: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """``L^-1 e_start`` for a unit lower-triangular Cholesky-type factor ``L`` (CSC ``indptr``,
    ``indices``, ``data``; the diagonal may be stored), whose column ``j`` has its nonzeros
    below the diagonal only in rows on the path from ``j`` to the root of its elimination tree
    (``parent`` (F,), -1 at a root): the solution's nonzeros are that path. Writes the path
    into ``path`` and the values into ``values`` (both at least as long as the path) and
    returns its length; ``work`` (F,) must be zero and is left zero."""
    k = 0
    j = start
    while j >= 0:
        path[k] = j
        k += 1
        j = parent[j]
    work[start] = 1.0
    for p in range(k):
        j = path[p]
        xj = work[j]
        if xj != 0.0:
            for q in range(indptr[j], indptr[j + 1]):
                r = indices[q]
                if r > j:
                    work[r] -= data[q] * xj
    for p in range(k):
        values[p] = work[path[p]]
        work[path[p]] = 0.0
    return k


@numba.njit(cache=True, nogil=True)
def _segment_crosses_triangle(
    p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> bool:  # pragma: no cover - compiled
    """Whether the segment ``p``-``q`` (3,) passes through the triangle ``a``, ``b``, ``c``
    (3,) strictly inside both (Moeller-Trumbore: its parameter in (0, 1), the barycentric
    coordinates of the crossing in (0, 1)); a segment in the triangle's plane does not."""
    e1x, e1y, e1z = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    e2x, e2y, e2z = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    dx, dy, dz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
    hx, hy, hz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * hx + e1y * hy + e1z * hz
    if det == 0.0:
        return False
    r = 1.0 / det
    sx, sy, sz = p[0] - a[0], p[1] - a[1], p[2] - a[2]
    u = (sx * hx + sy * hy + sz * hz) * r
    if u <= 0.0 or u >= 1.0:
        return False
    kx, ky, kz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = (dx * kx + dy * ky + dz * kz) * r
    if v <= 0.0 or u + v >= 1.0:
        return False
    t = (e2x * kx + e2y * ky + e2z * kz) * r
    return 0.0 < t < 1.0


@numba.njit(cache=True, nogil=True)
def _triangles_cross(nodes: np.ndarray, f: np.ndarray, g: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Whether triangles ``f`` and ``g`` (3,) node indices over ``nodes`` (N, 3) intersect: an
    edge of one passes through the other (two triangles in general position that intersect
    always have such an edge)."""
    for i in range(3):
        p, q = nodes[f[i]], nodes[f[(i + 1) % 3]]
        if _segment_crosses_triangle(p, q, nodes[g[0]], nodes[g[1]], nodes[g[2]]):
            return True
        p, q = nodes[g[i]], nodes[g[(i + 1) % 3]]
        if _segment_crosses_triangle(p, q, nodes[f[0]], nodes[f[1]], nodes[f[2]]):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _share_a_node(f: np.ndarray, g: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Whether triangles ``f`` and ``g`` (3,) node indices have a node in common."""
    for i in range(3):
        for j in range(3):
            if f[i] == g[j]:
                return True
    return False


@numba.njit(cache=True, nogil=True)
def _boxes_apart(lo: np.ndarray, hi: np.ndarray, f: int, g: int) -> bool:  # pragma: no cover - compiled
    """Whether the boxes ``lo[f]``-``hi[f]`` and ``lo[g]``-``hi[g]`` ((F, 3) corners) are apart."""
    for ax in range(3):
        if lo[f, ax] > hi[g, ax] or lo[g, ax] > hi[f, ax]:
            return True
    return False


@numba.njit(cache=True, nogil=True)
def crossing_triangle_pairs(
    nodes: np.ndarray, faces: np.ndarray, low: np.ndarray, cell_mm: float, shape: np.ndarray, big: np.ndarray
) -> np.ndarray:  # pragma: no cover - compiled
    """(K, 2) the pairs ``i < j`` of ``faces`` (F, 3) over ``nodes`` (N, 3) that intersect
    (:func:`_triangles_cross`) and share no node. Broad phase: each triangle not ``big`` (F,)
    bool is entered in the cells of a uniform grid (from ``low`` (3,), cubic cells of
    ``cell_mm``, ``shape`` (3,)) its bounding box overlaps; the triangles of one cell are tested
    in pairs whose boxes overlap, each pair in the one cell holding the lowest corner of the
    boxes' overlap; each big triangle is tested against every other whose box overlaps its own."""
    n = faces.shape[0]
    lo = np.empty((n, 3))
    hi = np.empty((n, 3))
    first = np.empty((n, 3), np.int64)
    last = np.empty((n, 3), np.int64)
    entries = 0
    for f in range(n):
        count = 1
        for ax in range(3):
            a, b, c = nodes[faces[f, 0], ax], nodes[faces[f, 1], ax], nodes[faces[f, 2], ax]
            lo[f, ax], hi[f, ax] = min(a, b, c), max(a, b, c)
            first[f, ax] = min(max(int(np.floor((lo[f, ax] - low[ax]) / cell_mm)), 0), shape[ax] - 1)
            last[f, ax] = min(max(int(np.floor((hi[f, ax] - low[ax]) / cell_mm)), 0), shape[ax] - 1)
            count *= last[f, ax] - first[f, ax] + 1
        if not big[f]:
            entries += count
    cells = np.empty(entries, np.int64)
    owners = np.empty(entries, np.int64)
    k = 0
    for f in range(n):
        if big[f]:
            continue
        for cz in range(first[f, 2], last[f, 2] + 1):
            for cy in range(first[f, 1], last[f, 1] + 1):
                for cx in range(first[f, 0], last[f, 0] + 1):
                    cells[k] = (cz * shape[1] + cy) * shape[0] + cx
                    owners[k] = f
                    k += 1
    order = np.argsort(cells, kind="mergesort")
    found = []
    start = 0
    while start < entries:
        cell = cells[order[start]]
        stop = start
        while stop < entries and cells[order[stop]] == cell:
            stop += 1
        cx = cell % shape[0]
        cy = (cell // shape[0]) % shape[1]
        cz = cell // (shape[0] * shape[1])
        for s in range(start, stop):
            f = owners[order[s]]
            for t in range(s + 1, stop):
                g = owners[order[t]]
                if _boxes_apart(lo, hi, f, g):
                    continue
                # the pair is tested in the cell of its boxes' overlap's lowest corner only
                if (
                    max(first[f, 0], first[g, 0]) != cx
                    or max(first[f, 1], first[g, 1]) != cy
                    or max(first[f, 2], first[g, 2]) != cz
                ):
                    continue
                if not _share_a_node(faces[f], faces[g]) and _triangles_cross(nodes, faces[f], faces[g]):
                    found.append((min(f, g), max(f, g)))
        start = stop
    for f in range(n):
        if not big[f]:
            continue
        for g in range(n):
            if g == f or (big[g] and g < f):  # a pair of big ones once
                continue
            if _boxes_apart(lo, hi, f, g):
                continue
            if not _share_a_node(faces[f], faces[g]) and _triangles_cross(nodes, faces[f], faces[g]):
                found.append((min(f, g), max(f, g)))
    out = np.empty((len(found), 2), np.int64)
    for i in range(len(found)):
        out[i, 0], out[i, 1] = found[i]
    return out


@numba.njit(cache=True, nogil=True)
def count_crossings(nodes: np.ndarray, these: np.ndarray, others: np.ndarray) -> int:  # pragma: no cover - compiled
    """How many pairs of a triangle of ``these`` (A, 3) and one of ``others`` (B, 3) node
    indices over ``nodes`` (N, 3) that share no node cross each other (:func:`_triangles_cross`)."""
    count = 0
    for i in range(these.shape[0]):
        f = these[i]
        lo_f = np.minimum(np.minimum(nodes[f[0]], nodes[f[1]]), nodes[f[2]])
        hi_f = np.maximum(np.maximum(nodes[f[0]], nodes[f[1]]), nodes[f[2]])
        for j in range(others.shape[0]):
            g = others[j]
            apart = False
            for ax in range(3):
                lo_g = min(nodes[g[0], ax], nodes[g[1], ax], nodes[g[2], ax])
                hi_g = max(nodes[g[0], ax], nodes[g[1], ax], nodes[g[2], ax])
                if lo_g > hi_f[ax] or lo_f[ax] > hi_g:
                    apart = True
                    break
            if not apart and not _share_a_node(f, g) and _triangles_cross(nodes, f, g):
                count += 1
    return count


@numba.njit(cache=True, nogil=True)
def count_crossings_moved(
    nodes: np.ndarray, these: np.ndarray, others: np.ndarray, moved: np.ndarray, trials: np.ndarray, tried: np.ndarray
) -> np.ndarray:  # pragma: no cover - compiled
    """(T,) :func:`count_crossings` of ``these`` against ``others`` with the nodes ``moved``
    (K,) at ``trials[t]`` (T, K, 3), for the trials ``tried`` (T,) bool (-1 for the others).
    ``nodes`` is changed while counting and restored before returning."""
    keep = nodes[moved].copy()
    counts = np.full(trials.shape[0], -1, np.int64)
    for t in range(trials.shape[0]):
        if not tried[t]:
            continue
        for k in range(moved.shape[0]):
            nodes[moved[k]] = trials[t, k]
        counts[t] = count_crossings(nodes, these, others)
    for k in range(moved.shape[0]):
        nodes[moved[k]] = keep[k]
    return counts
