"""The tetrahedron's face tables and read-only arrays: what every mesh module shares.

This module imports nothing of iavca but its errors, so that any module may import it.
"""

from __future__ import annotations

import numpy as np

from ..errors import ModelError

#: Faces of a positively oriented tet (a, b, c, d) with outward normals (right hand rule).
TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
#: The same four faces in opposite-corner order: face k is the one opposite corner k (outward
#: normals for a positive tet).
OPPOSITE_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
#: The 6 edges (a, b) of a tet, in the order every per-edge table and result uses.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
#: For each of the 6 edges (a, b) of a tet (:data:`TET_EDGES`), the two corners off the edge
#: (c, d); the dihedral angle at edge (a, b) is between the faces opposite c and opposite d.
EDGE_OPPOSITE_CORNERS = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]], dtype=np.int64)
for _table in (TET_FACES, OPPOSITE_FACES, TET_EDGES, EDGE_OPPOSITE_CORNERS):
    _table.flags.writeable = False


def readonly(array: np.ndarray, dtype: np.dtype | type | None = None, name: str = "array") -> np.ndarray:
    """Return ``array`` as a C-contiguous read-only array of ``dtype`` (default: its own).

    An array that is already read-only, contiguous and of that dtype is shared, not
    copied (this is how :meth:`FEModel.with_nodes` shares topology); anything else is
    copied so that no caller keeps a writable alias.

    :raises ModelError: ``array`` cannot be cast to ``dtype`` (``name`` says which array).
    """
    arr = np.asarray(array)
    dtype = arr.dtype if dtype is None else np.dtype(dtype)
    if arr.dtype != dtype and arr.size and not np.can_cast(arr.dtype, dtype, casting="same_kind"):
        raise ModelError(f"`{name}` must be {np.dtype(dtype).name}, got dtype {arr.dtype}")
    if arr.dtype == dtype and arr.flags.c_contiguous and not arr.flags.writeable:
        return arr
    out = np.array(arr, dtype=dtype, order="C", copy=True)
    out.flags.writeable = False
    return out


def present(indices: np.ndarray, size: int) -> np.ndarray:
    """(K,) int64, ascending: the distinct values of ``indices`` (any shape, each in
    ``0..size-1``), as ``np.unique`` gives them, found by marking a (size,) mask when there are
    many (linear time: the gate's element and node sets of ~10^5-10^6 entries, where sorting or
    hashing costs ~0.3 s a call at standard resolution)."""
    flat = np.asarray(indices).ravel()
    if 8 * flat.size < size:  # few: sorting them is cheaper than a pass over the mask
        return np.unique(flat).astype(np.int64, copy=False)
    mask = np.zeros(size, bool)
    mask[flat] = True
    return np.flatnonzero(mask)
