"""Per-element metrics of tetrahedra, vectorized over all elements (or compiled loops).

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

import numpy as np

from .topology import EDGE_OPPOSITE_CORNERS, OPPOSITE_FACES

#: Relative size below which a tetrahedron counts as degenerate (zero volume): the
#: absolute scaled Jacobian, which is 1 for a regular tet and scale-free.
DEGENERATE_SCALED_JACOBIAN = 1e-9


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


def volumes_and_scaled_jacobians(
    nodes: np.ndarray, tets: np.ndarray, which: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """((K,) :func:`signed_volumes`, (K,) :func:`scaled_jacobians`) of the elements ``which``
    (K,) indices of ``tets`` (M, 4) (default all), from one compiled pass over their corners
    (:func:`iavca.mesh.kernels.volumes_and_sj`)."""
    from .kernels import volumes_and_sj

    nodes, tets, which = _compiled_inputs(nodes, tets, which)
    volumes, sj = np.empty(which.size), np.empty(which.size)
    bad = volumes_and_sj(nodes, tets, which, volumes, sj)
    if bad >= 0:
        raise IndexError(
            f"element {which[bad]}: element or node index out of range ({len(tets)} elements, {len(nodes)} nodes)"
        )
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


def _dihedrals_from_corners(p: np.ndarray, *, with_face_squares: bool = False):
    """(M, 6) dihedral angles from (4, M, 3) corners, computed per component (structure of
    arrays: 3 x 3 algebra on (M,) vectors is what numpy does fastest); with
    ``with_face_squares`` also the (4, M) squared doubled areas of the faces opposite each
    corner (the normals' squared lengths)."""
    x = [[p[k][:, i] for i in range(3)] for k in range(4)]  # x[corner][axis] (M,)

    def sub(a: int, b: int) -> list[np.ndarray]:
        return [x[a][i] - x[b][i] for i in range(3)]

    def cross(u: list[np.ndarray], v: list[np.ndarray]) -> list[np.ndarray]:
        return [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]

    # Outward normals (for positive orientation) of the faces opposite corners 0..3.
    normals = [
        cross(sub(2, 1), sub(3, 1)),
        cross(sub(3, 0), sub(2, 0)),
        cross(sub(1, 0), sub(3, 0)),
        cross(sub(2, 0), sub(1, 0)),
    ]
    square = [n[0] ** 2 + n[1] ** 2 + n[2] ** 2 for n in normals]
    out = np.empty((p.shape[1], 6))
    for edge, (i, j) in enumerate(EDGE_OPPOSITE_CORNERS):
        a, b = normals[i], normals[j]
        c = cross(a, b)
        angle = np.pi - np.arctan2(np.sqrt(c[0] ** 2 + c[1] ** 2 + c[2] ** 2), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
        angle[(square[i] == 0) | (square[j] == 0)] = np.nan
        out[:, edge] = angle
    return (out, np.array(square)) if with_face_squares else out


def corner_measures(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """((M,) smallest altitude, (M,) smallest dihedral (rad), (M,) scaled Jacobian) of tets
    given by their corners ``p`` (4, M, 3); the altitude is signed (negative when inverted)."""
    volume, sj = _sj_from_corners(p, with_volumes=True)
    angles, squares = _dihedrals_from_corners(p, with_face_squares=True)
    largest = np.sqrt(squares.max(axis=0))  # twice the largest face area
    altitude = np.where(largest > 0, 6.0 * volume / np.where(largest > 0, largest, 1.0), 0.0)  # 3 V / area
    return altitude, np.nan_to_num(angles, nan=0.0).min(axis=1), sj


def min_max_dihedral(
    nodes: np.ndarray, tets: np.ndarray, which: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """((M,) minimum, (M,) maximum) dihedral angle of each tet, radians (0 and pi if a face
    has no area); of the elements ``which`` (K,) indices only, if given (compiled:
    :func:`iavca.mesh.kernels.min_max_dihedrals`)."""
    from .kernels import min_max_dihedrals

    nodes, tets, which = _compiled_inputs(nodes, tets, which)
    smallest, largest = np.empty(which.size), np.empty(which.size)
    min_max_dihedrals(nodes, tets, which, OPPOSITE_FACES, EDGE_OPPOSITE_CORNERS, smallest, largest)
    return smallest, largest


def degenerate_elements(sj: np.ndarray) -> np.ndarray:
    """(M,) bool: elements whose scaled Jacobian ``sj`` (M,) is (numerically) zero."""
    return np.abs(sj) < DEGENERATE_SCALED_JACOBIAN


def inverted_elements(volumes_mm3: np.ndarray, sj: np.ndarray) -> np.ndarray:
    """(M,) bool: elements of negative signed volume that are not degenerate."""
    return (volumes_mm3 < 0) & ~degenerate_elements(sj)


def altitudes(nodes: np.ndarray, tets: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
    """(K,) the smallest altitude of each tet (units of ``nodes``): 3 |V| over its largest face
    area, the characteristic length an explicit solver's time step is taken from (0 for a flat
    element); of the elements ``which`` (K,) indices only, if given (compiled:
    :func:`iavca.mesh.kernels.min_altitudes`)."""
    from .kernels import min_altitudes

    nodes, tets, which = _compiled_inputs(nodes, tets, which)
    out = np.empty(which.size)
    min_altitudes(nodes, tets, which, OPPOSITE_FACES, out)
    return out


def needle_elements(nodes: np.ndarray, tets: np.ndarray, min_altitude: float, min_dihedral_rad: float) -> np.ndarray:
    """(K,) indices of the elements whose smallest altitude (units of ``nodes``) or smallest
    dihedral angle (radians) is below the bound: what limits an explicit solver's time step.
    The dihedrals are measured only where the scaled Jacobian allows one below the bound (it is
    at most sqrt(2) times the sine of the smallest dihedral, see
    :meth:`iavca.repositioning.pose_quality.PoseAssessor`): a few elements of a mesh."""
    small = altitudes(nodes, tets) < min_altitude
    maybe = np.flatnonzero(
        scaled_jacobians(nodes, tets) <= np.sqrt(2.0) * np.sin(min(min_dihedral_rad, np.pi / 2)) + 1e-9
    )
    if maybe.size:
        small[maybe[min_max_dihedral(nodes, tets, maybe)[0] < min_dihedral_rad]] = True
    return np.flatnonzero(small)


def vertex_normals(nodes_mm: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) area-weighted unit normals at the nodes of the triangles ``faces`` (K, 3) over
    ``nodes_mm`` (N, 3) (outward for the boundary faces of positive tets); 0 at other nodes."""
    nodes_mm = np.asarray(nodes_mm, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    p = nodes_mm[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    corners = faces.T.ravel()  # corner 0 of every face, then corner 1, then corner 2
    out = np.stack(
        [np.bincount(corners, weights=np.tile(n[:, d], 3), minlength=len(nodes_mm)) for d in range(3)], axis=1
    )
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, length, out=np.zeros_like(out), where=length > 0)
