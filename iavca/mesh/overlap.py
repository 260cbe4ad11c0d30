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

import numpy as np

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
