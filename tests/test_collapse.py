"""Edge collapse of needle elements (iavca.mesh.collapse): a point placed a hair from another
makes needles that the collapse removes, keeping the boundary, the labels and the orientation."""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from iavca.mesh.collapse import collapse_needles
from iavca.mesh.metrics import altitudes, needle_elements, signed_volumes
from iavca.mesh.model import outer_faces


def _block_with_a_near_duplicate():
    """A Delaunay block of jittered grid points (10 mm spacing) and one extra point 0.2 mm from
    an interior one; labels 1 (x < 20 mm) and 2."""
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(*[np.arange(5.0) * 10.0] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    inner = np.all((grid > 0) & (grid < 40), axis=1)
    grid[inner] += rng.uniform(-2.0, 2.0, size=(int(inner.sum()), 3))
    centre = int(np.flatnonzero(inner)[13])
    nodes = np.vstack([grid, grid[centre] + [0.2, 0.05, -0.1]])
    tets = Delaunay(nodes).simplices.astype(np.int64)
    flip = signed_volumes(nodes, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    tets = tets[signed_volumes(nodes, tets) > 1e-9]  # Delaunay's flat slivers on the hull
    labels = np.where(nodes[tets].mean(axis=1)[:, 0] < 20.0, 1, 2).astype(np.int32)
    return nodes, tets, labels, len(nodes) - 1


def test_the_collapse_removes_the_needles_of_a_near_duplicate_node():
    nodes, tets, labels, extra = _block_with_a_near_duplicate()
    near = np.flatnonzero(np.any(tets == extra, axis=1))
    assert altitudes(nodes, tets[near]).min() < 0.2  # needles around the extra point
    on_boundary = np.zeros(len(nodes), bool)
    on_boundary[outer_faces(tets, len(nodes)).ravel()] = True
    fixed = np.zeros(len(nodes), bool)
    out = collapse_needles(nodes, tets, labels, fixed, on_boundary, min_altitude_mm=0.5, min_dihedral_deg=0.0)
    assert out.collapses >= 1 and out.needles_after < out.needles_before
    assert out.new_of_old[extra] == -1 or out.new_of_old[:extra].max() + 1 == len(out.nodes_mm) - 1
    assert np.all(signed_volumes(out.nodes_mm, out.tets) > 0)  # nothing inverted
    kept = out.new_of_old >= 0
    assert np.array_equal(out.nodes_mm, nodes[kept])  # surviving nodes never move
    # the boundary stays a closed surface (each of its edges in two of its faces), and the
    # volume of each label is kept up to the short edges' lengths
    skin = outer_faces(out.tets, len(out.nodes_mm))
    edges = np.sort(skin[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    assert np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2)
    for label in (1, 2):
        before = signed_volumes(nodes, tets[labels == label]).sum()
        after = signed_volumes(out.nodes_mm, out.tets[out.labels == label]).sum()
        assert abs(after - before) < 0.2 * 10.0**2  # at most a 0.2 mm layer over a 10 mm face
    assert not np.any(altitudes(out.nodes_mm, out.tets) < 0.2)


def test_a_fixed_node_is_never_merged_away():
    nodes, tets, labels, extra = _block_with_a_near_duplicate()
    on_boundary = np.zeros(len(nodes), bool)
    on_boundary[outer_faces(tets, len(nodes)).ravel()] = True
    fixed = np.ones(len(nodes), bool)  # nothing may go
    out = collapse_needles(nodes, tets, labels, fixed, on_boundary, min_altitude_mm=0.5, min_dihedral_deg=0.0)
    assert out.collapses == 0 and np.all(out.new_of_old >= 0)
    assert len(needle_elements(out.nodes_mm, out.tets, 0.5, 0.0)) == out.needles_before
