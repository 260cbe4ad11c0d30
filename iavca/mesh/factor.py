"""A sparse symmetric positive-definite matrix factored once and solved many times (the
interior relaxation's stiffness matrix, :mod:`iavca.repositioning.relaxation`), and blocks of
its inverse for a growing set of rows (the relaxation's contacts).

SuperLU (SciPy) factors the matrix in symmetric mode, pivoting on the diagonal, after METIS's
nested-dissection ordering (Karypis and Kumar, SIAM J. Sci. Comput. 20(1) 1998, through
``pymetis``), which on a mesh's stiffness matrix fills far less than SuperLU's own
minimum-degree ordering: on a standard avatar's relaxation (115,505 free nodes) 33 M instead
of 48 M nonzeros in L + U, the factor in ~5 s instead of ~12 s, each solve ~30 % faster.
Factored so, ``A = L D L^T`` (``U = D L^T`` to rounding) and an entry of the inverse is

    (A^-1)_ij = w_i^T D^-1 w_j,   w_i = L^-1 e_i,

where ``w_i`` is nonzero only on the path from ``i`` to the root of the elimination tree
(Gilbert, SIAM J. Matrix Anal. Appl. 15(1) 1994): 0.8-2.4 thousand rows of the 115,505 there,
solved in about a millisecond (:func:`iavca.mesh.kernels.unit_lower_path_solve`) instead of a
full solve (~60 ms). :class:`InverseBlock` keeps those half columns. ``ordering="mmd"`` keeps
SuperLU's own ordering and finds the inverse's entries by full solves: the slower exact path
(the same results to rounding).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import SuperLU, splu

from ..errors import InputError
from . import kernels

#: The fill-reducing orderings: METIS's nested dissection, or SuperLU's minimum degree.
ORDERINGS = ("metis", "mmd")


@dataclass(frozen=True, eq=False)
class Factor:
    """The factor of an (F, F) matrix ``A``: SuperLU's of ``A[order][:, order]``; with METIS's
    order also its ``L D L^T`` form: ``lower`` L (CSC, unit diagonal), ``parent`` (F,) its
    elimination tree (-1 at a root), ``diagonal`` (F,) D, all in the factored order."""

    lu: SuperLU
    #: (F,) the rows of ``A`` in the order factored (None: SuperLU ordered them itself)
    order: np.ndarray | None
    lower: sp.csc_matrix | None = None
    parent: np.ndarray | None = None
    diagonal: np.ndarray | None = None

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``A^-1 rhs`` for ``rhs`` (F,) or (F, K)."""
        rhs = np.asarray(rhs, dtype=np.float64)
        if self.order is None:
            return self.lu.solve(rhs)
        out = np.empty_like(rhs)
        out[self.order] = self.lu.solve(rhs[self.order])
        return out

    @cached_property
    def position(self) -> np.ndarray:
        """(F,) where each row of ``A`` is in the factored order (the inverse of ``order``)."""
        out = np.empty(self.order.size, np.int64)
        out[self.order] = np.arange(self.order.size)
        return out

    def half_columns(self, rows: np.ndarray) -> sp.csc_matrix:
        """(F, K) ``L^-1 e`` of each row of ``A`` in ``rows`` (K,), in the factored order
        (with METIS's order only)."""
        position, lower, n = self.position, self.lower, self.order.size
        work, path, values = np.zeros(n), np.empty(n, np.int64), np.empty(n)
        indices, data, starts = [], [], [0]
        for row in rows:
            k = kernels.unit_lower_path_solve(
                lower.indptr, lower.indices, lower.data, self.parent, int(position[row]), work, path, values
            )
            indices.append(path[:k].copy())
            data.append(values[:k].copy())
            starts.append(starts[-1] + k)
        if not indices:
            return sp.csc_matrix((n, 0))
        return sp.csc_matrix((np.concatenate(data), np.concatenate(indices), np.array(starts)), shape=(n, len(rows)))


class InverseBlock:
    """``(A^-1)[rows][:, rows]`` of a :class:`Factor`'s matrix for a set of rows that grows a
    few at a time (:meth:`add`): ``rows`` (C,), ``block`` (C, C)."""

    def __init__(self, factor: Factor):
        self.factor = factor
        self.rows = np.zeros(0, np.int64)
        self.block = np.zeros((0, 0))
        n = factor.lu.shape[0]
        self._half = sp.csc_matrix((n, 0))  # the rows' half columns (METIS's order)

    def add(self, rows: np.ndarray) -> None:
        """Take in the rows ``rows`` (K,), none of them in yet."""
        rows = np.asarray(rows, np.int64)
        if self.factor.lower is not None:
            half = self.factor.half_columns(rows)
            scaled = sp.diags(1.0 / self.factor.diagonal) @ half
            cross, own = (self._half.T @ scaled).toarray(), (half.T @ scaled).toarray()
            self._half = sp.hstack([self._half, half], format="csc")
        else:
            unit = np.zeros((self.factor.lu.shape[0], rows.size))
            unit[rows, np.arange(rows.size)] = 1.0
            columns = self.factor.solve(unit)
            cross, own = columns[self.rows], columns[rows]
        count = self.rows.size
        block = np.empty((count + rows.size, count + rows.size))
        block[:count, :count] = self.block
        block[:count, count:] = cross
        block[count:, :count] = cross.T
        block[count:, count:] = 0.5 * (own + own.T)
        self.rows, self.block = np.concatenate([self.rows, rows]), block


def spd_factor(matrix: sp.spmatrix, ordering: str = "metis") -> Factor:
    """The :class:`Factor` of the sparse symmetric positive-definite ``matrix`` (F, F), its rows
    and columns ordered by ``ordering`` (:data:`ORDERINGS`).

    :raises InputError: an unknown ordering.
    """
    if ordering not in ORDERINGS:
        raise InputError("unknown ordering", field="ordering", expected=" or ".join(ORDERINGS), actual=ordering)
    options = {"SymmetricMode": True}
    matrix = sp.csr_matrix(matrix, dtype=np.float64)
    n = matrix.shape[0]
    if ordering == "mmd" or n < 3:
        return Factor(splu(matrix.tocsc(), permc_spec="MMD_AT_PLUS_A", options=options), None)
    import pymetis

    graph = matrix.copy()
    graph.setdiag(0.0)
    graph.eliminate_zeros()
    order, _ = pymetis.nested_dissection(pymetis.CSRAdjacency(graph.indptr, graph.indices))
    order = np.asarray(order, dtype=np.int64)
    # pivoting on the diagonal, as a Cholesky factorization does: L D L^T in METIS's order
    lu = splu(matrix[order][:, order].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0, options=options)
    identity = np.arange(n)
    if not (np.array_equal(lu.perm_r, identity) and np.array_equal(lu.perm_c, identity)):
        return Factor(lu, order)  # SuperLU reordered it after all: full solves for the inverse
    lower = lu.L.tocsc()
    lower.sort_indices()
    first, counts = lower.indptr[:-1], np.diff(lower.indptr)
    if not np.array_equal(lower.indices[first], identity):  # each column starts at its diagonal
        return Factor(lu, order)
    # the elimination tree: each column's parent is its first row below the diagonal
    parent = np.where(counts > 1, lower.indices[np.minimum(first + 1, lower.nnz - 1)], -1).astype(np.int64)
    return Factor(lu, order, lower, parent, lu.U.diagonal().copy())
