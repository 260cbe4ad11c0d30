"""Where a posed body overlaps itself: skin nodes lying inside its other elements.

A skinned mesh has no contact. Where a joint flexes far, the tissue on the inside of the joint
is pushed together (the belly and the flexed thigh in a squat, the back of the thigh and the
calf), and where two parts of the body come close (the arm and the flank) one side can pass
into the other without any element inverting: every element keeps a positive volume, but two
sheets of tissue occupy the same space. A finite-element solver does not see this as an error
(there is no contact between parts of one mesh unless one is defined), so it is measured: the
skin nodes that lie strictly inside an element of the same body (none at rest, a skin node
being a corner of its own elements only), and the pairs of skin triangles that cross each
other (two sheets of skin passing through each other; none at rest).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .model import FEModel

#: Barycentric margin within which a point counts as on a tet's face, not inside it.
EPS = 1e-9
#: The grid binning the skin nodes has cells of this size (mm), about an element of the
#: standard mesh: a tet's bounding box then overlaps a few cells; larger where the points
#: spread so far that the grid would have more than MAX_CELLS cells.
CELL_MM = 10.0
MAX_CELLS = 4_000_000
#: A triangle whose box is longer than this many cells is not binned but tested against every
#: other: a broken pose's few huge triangles would otherwise fill the whole grid each.
BIG_CELLS = 4.0


def skin_inside_body(model: FEModel, nodes_mm: np.ndarray | None = None) -> np.ndarray:
    """(K,) indices, ascending, of ``model``'s skin nodes (its boundary nodes) that lie strictly
    inside one of its elements, the nodes at ``nodes_mm`` (N, 3) mm (default: the model's own);
    ~0.2 s at standard resolution."""
    nodes = np.ascontiguousarray(model.nodes_mm if nodes_mm is None else nodes_mm, dtype=np.float64)
    skin = model.boundary_nodes
    return skin[points_strictly_inside(nodes[skin], nodes, model.tets)]


def crossing_skin_faces(model: FEModel, nodes_mm: np.ndarray | None = None) -> np.ndarray:
    """(K, 2) indices into ``model.boundary_faces`` of the pairs of skin triangles that cross
    each other (an edge of one passes through the other; pairs sharing a node are not tested),
    the nodes at ``nodes_mm`` (N, 3) mm (default: the model's own); each row ascending, rows in
    ascending order. ~0.1 s at standard resolution (83,216 triangles)."""
    nodes = np.ascontiguousarray(model.nodes_mm if nodes_mm is None else nodes_mm, dtype=np.float64)
    return crossing_faces(nodes, model.boundary_faces)


def crossing_faces(nodes_mm: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K, 2) the pairs of ``faces`` (F, 3) over ``nodes_mm`` (N, 3) that cross each other
    (:func:`iavca.mesh.kernels.crossing_triangle_pairs`, binned in a grid of ``CELL_MM`` cells,
    or as large as 99 % of the triangles (so each spans a few cells), or larger where they
    spread far, see ``MAX_CELLS``; the 1 % spanning more than ``BIG_CELLS`` cells are tested
    against all), rows ascending and sorted."""
    from .kernels import crossing_triangle_pairs

    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if len(faces) < 2:
        return np.zeros((0, 2), np.int64)
    nodes = np.ascontiguousarray(nodes_mm, dtype=np.float64)
    a, b, c = nodes[faces[:, 0]], nodes[faces[:, 1]], nodes[faces[:, 2]]
    lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    low, size = lo.min(axis=0), hi.max(axis=0) - lo.min(axis=0)
    extent = (hi - lo).max(axis=1)  # (F,) each triangle's largest box side
    k = int(0.99 * (len(extent) - 1))
    cell_mm = max(CELL_MM, float(np.partition(extent, k)[k]), float(np.prod(size) / MAX_CELLS) ** (1 / 3))
    shape = np.floor(size / cell_mm).astype(np.int64) + 1
    big = extent > BIG_CELLS * cell_mm
    pairs = crossing_triangle_pairs(nodes, faces, low, cell_mm, shape, big)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


@dataclass(frozen=True, eq=False)
class Overlap:
    """How a posed body overlaps itself at one set of positions: ``inside`` (K,) ascending, the
    skin nodes strictly inside one of its elements (:func:`skin_inside_body`), and ``pairs``
    (P, 2) the crossing pairs of its skin triangles (:func:`crossing_skin_faces`).

    :meth:`after` counts them again after some nodes moved, looking only where those nodes are
    (a gate step moves a few hundred of the standard body's 167k nodes): the same result as
    :meth:`of`, in a tenth of its time."""

    inside: np.ndarray
    pairs: np.ndarray

    @classmethod
    def of(cls, model: FEModel, nodes_mm: np.ndarray) -> Overlap:
        """The overlap of ``model`` at ``nodes_mm`` (N, 3) mm, counted over the whole body: the
        two counts at once on two threads (their kernels release the GIL; 0.19 -> 0.12 s at
        standard resolution)."""
        with ThreadPoolExecutor(max_workers=1) as pool:
            inside = pool.submit(skin_inside_body, model, nodes_mm)
            pairs = crossing_skin_faces(model, nodes_mm)
            return cls(inside.result(), pairs)

    def nodes(self, faces: np.ndarray) -> np.ndarray:
        """(K,) ascending: the skin nodes inside the body or at a corner of a crossing pair of
        ``faces`` (the model's boundary faces, (F, 3))."""
        return np.union1d(self.inside, np.unique(faces[self.pairs]))

    def after(self, model: FEModel, before_mm: np.ndarray, after_mm: np.ndarray) -> Overlap:
        """The overlap at ``after_mm`` (N, 3), this being the one at ``before_mm``: only the
        skin nodes within reach of a moved node are tested again (a node inside an element lies
        within the element's longest edge of each corner, and an element that changed has a
        moved corner), and only the skin triangles with a moved corner against those near them
        (two crossing triangles lie within their two longest edges of each other's corners)."""
        moved = np.flatnonzero(np.any(after_mm != before_mm, axis=1))
        if not moved.size:
            return self
        before = np.ascontiguousarray(before_mm, dtype=np.float64)
        after = np.ascontiguousarray(after_mm, dtype=np.float64)
        changed = model.tets[np.unique(model.node_elements.of_many(moved))]
        reach = max(_longest_edge(before, changed), _longest_edge(after, changed))
        skin, faces = model.boundary_nodes, model.boundary_faces
        span = _crossing_span(after, faces, moved)
        distance_after = _distance(after[moved], after[skin], max(reach, span))
        retest = skin[(_distance(before[moved], before[skin], reach) <= reach) | (distance_after <= reach)]
        found = retest[points_strictly_inside(after[retest], after, model.tets)]
        inside = np.union1d(np.setdiff1d(self.inside, retest, assume_unique=True), found)
        close = np.zeros(len(after), bool)
        close[skin[distance_after <= span]] = True
        return Overlap(inside, _crossing_near(after, faces, self.pairs, moved, close))


def crossing_faces_after(nodes_mm: np.ndarray, faces: np.ndarray, pairs: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """(K, 2) as :func:`crossing_faces` of ``faces`` (F, 3) at ``nodes_mm`` (N, 3), ``pairs``
    being the crossing pairs before the nodes ``moved`` (M,) moved: the pairs without a moved
    corner are kept, and the triangles with one are tested against those near them."""
    x = np.ascontiguousarray(nodes_mm, dtype=np.float64)
    span = _crossing_span(x, faces, moved)
    corners = np.unique(faces)
    close = np.zeros(len(x), bool)
    close[corners[_distance(x[moved], x[corners], span) <= span]] = True
    return _crossing_near(x, faces, pairs, moved, close)


def _crossing_span(nodes_mm: np.ndarray, faces: np.ndarray, moved: np.ndarray) -> float:
    """How far (mm) a triangle crossing one with a corner in ``moved`` can have its corners
    from that corner: the two triangles' longest edges (they share a point)."""
    is_moved = np.zeros(len(nodes_mm), bool)
    is_moved[moved] = True
    return _longest_edge(nodes_mm, faces[is_moved[faces].any(axis=1)]) + _longest_edge(nodes_mm, faces)


def _crossing_near(
    nodes_mm: np.ndarray, faces: np.ndarray, pairs: np.ndarray, moved: np.ndarray, close: np.ndarray
) -> np.ndarray:
    """The crossing pairs after ``moved`` moved: ``pairs`` without a moved corner, and those
    found among the triangles with a corner ``close`` (N,) bool to one."""
    is_moved = np.zeros(len(nodes_mm), bool)
    is_moved[moved] = True
    touched = is_moved[faces].any(axis=1)
    if not touched.any():
        return pairs
    kept = pairs[~(touched[pairs[:, 0]] | touched[pairs[:, 1]])]
    nearby = np.flatnonzero(close[faces].any(axis=1) | touched)
    found = nearby[crossing_faces(nodes_mm, faces[nearby])]
    found = found[touched[found[:, 0]] | touched[found[:, 1]]]
    out = np.vstack([kept, found])
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def _longest_edge(nodes_mm: np.ndarray, cells: np.ndarray) -> float:
    """The longest edge (mm) of ``cells`` (C, 3 or 4) over ``nodes_mm``; 0 for none."""
    if not len(cells):
        return 0.0
    p = nodes_mm[cells]
    k = cells.shape[1]
    d = np.concatenate([p[:, i] - p[:, j] for i in range(k) for j in range(i + 1, k)])
    return float(np.sqrt(np.einsum("ij,ij->i", d, d).max()))


def _distance(centres: np.ndarray, points: np.ndarray, radius_mm: float) -> np.ndarray:
    """(P,) the distance (mm) from each of ``points`` (P, 3) to the nearest of ``centres``
    (C, 3) where that is within ``radius_mm`` (slightly widened against rounding), else inf."""
    distance, _ = cKDTree(centres).query(points, distance_upper_bound=radius_mm * (1 + 1e-9) + 1e-9)
    return distance


def points_strictly_inside(points: np.ndarray, nodes_mm: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(K,) bool: which ``points`` (K, 3) lie inside one of ``tets`` (M, 4) over ``nodes_mm``
    (N, 3) by more than ``EPS`` in every barycentric coordinate (a corner of a tet, or a point
    on its faces, is not inside it). The points are binned in a grid of ``CELL_MM`` cells (or
    larger, see ``MAX_CELLS``) and
    one compiled pass over the tets tests those near each tet's bounding box
    (:func:`iavca.mesh.kernels.points_strictly_in_tets`): a few points against every tet."""
    from .kernels import points_strictly_in_tets

    points = np.ascontiguousarray(points, dtype=np.float64)
    inside = np.zeros(len(points), bool)
    if not len(points) or not len(tets):
        return inside
    low = points.min(axis=0)
    size = points.max(axis=0) - low
    cell_mm = max(CELL_MM, float(np.prod(size) / MAX_CELLS) ** (1 / 3))
    shape = np.floor(size / cell_mm).astype(np.int64) + 1
    cells = np.minimum(np.floor((points - low) / cell_mm).astype(np.int64), shape - 1)
    flat = (cells[:, 2] * shape[1] + cells[:, 1]) * shape[0] + cells[:, 0]
    order = np.argsort(flat, kind="stable")
    start = np.zeros(int(shape.prod()) + 1, np.int64)
    np.cumsum(np.bincount(flat, minlength=len(start) - 1), out=start[1:])
    points_strictly_in_tets(
        points,
        np.ascontiguousarray(nodes_mm, dtype=np.float64),
        np.ascontiguousarray(tets, dtype=np.int64),
        low,
        cell_mm,
        shape,
        start,
        order,
        EPS,
        inside,
    )
    return inside
