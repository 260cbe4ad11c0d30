"""The sparse factorization of the relaxation (iavca.mesh.factor): METIS's ordering gives the
same solutions as SuperLU's own, with less fill."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import interior_free, make_model

from iavca.anatomy.weights import assemble_stiffness, barycentric_gradients
from iavca.errors import InputError
from iavca.mesh.factor import InverseBlock, spd_factor


def _stiffness(n: int):
    """The free-free block of a jittered block's stiffness matrix (what the relaxation factors)."""
    model = make_model(n, jitter=0.1)
    grads, volumes = barycentric_gradients(model.nodes_mm, model.tets)
    stiffness = assemble_stiffness(model.tets, grads, volumes, model.n_nodes)
    free = np.flatnonzero(interior_free(model))
    return stiffness[free][:, free]


def test_both_orderings_solve_the_system_to_rounding_and_metis_fills_less():
    matrix = _stiffness(8)
    rng = np.random.default_rng(0)
    rhs = rng.normal(size=(matrix.shape[0], 3))
    metis, mmd = spd_factor(matrix), spd_factor(matrix, "mmd")
    for factor in (metis, mmd):
        x = factor.solve(rhs)
        assert np.abs(matrix @ x - rhs).max() < 1e-9 * np.abs(rhs).max()
        assert np.abs(matrix @ factor.solve(rhs[:, 0]) - rhs[:, 0]).max() < 1e-9 * np.abs(rhs).max()
    np.testing.assert_allclose(metis.solve(rhs), mmd.solve(rhs), atol=1e-10 * np.abs(mmd.solve(rhs)).max())
    assert metis.lu.L.nnz + metis.lu.U.nnz < mmd.lu.L.nnz + mmd.lu.U.nnz


def test_an_unknown_ordering_is_refused():
    with pytest.raises(InputError, match="ordering"):
        spd_factor(_stiffness(3), "amd")


def test_the_inverse_block_grows_exactly_by_half_columns_and_by_solves():
    """Rows taken in a few at a time: the block of A^-1 (through the half columns L^-1 e_i of
    METIS's L D L^T, and through full solves with SuperLU's own order) equals the dense inverse's."""
    matrix = _stiffness(8)
    inverse = np.linalg.inv(matrix.toarray())
    rows = np.random.default_rng(1).choice(matrix.shape[0], 40, replace=False)
    metis, mmd = spd_factor(matrix), spd_factor(matrix, "mmd")
    assert metis.lower is not None and mmd.lower is None
    for factor in (metis, mmd):
        block = InverseBlock(factor)
        for chunk in (rows[:1], rows[1:15], rows[15:]):
            block.add(chunk)
        np.testing.assert_array_equal(block.rows, rows)
        np.testing.assert_allclose(block.block, inverse[np.ix_(rows, rows)], atol=1e-12 * np.abs(inverse).max())
    half = metis.half_columns(rows[:5])  # nonzero only on each row's path to the elimination tree's root
    assert half.nnz < 0.5 * half.shape[0] * half.shape[1]
