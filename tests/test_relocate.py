"""Vertex relocation of needle elements (iavca.mesh.relocate): a node squashed onto its
element's opposite face, and a sliver, are lifted above the bounds by moving free nodes only,
within their bounds, with nothing inverted or made worse; the quality gate does it in a posed
frame."""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from iavca.mesh.metrics import altitudes, min_max_dihedral, needle_elements, scaled_jacobians, signed_volumes
from iavca.mesh.model import FEModel
from iavca.mesh.relocate import relocate_needles
from iavca.mesh.topology import OPPOSITE_FACES


def _block(seed: int = 5) -> FEModel:
    """A Delaunay block of jittered grid points, 10 mm spacing."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.arange(6.0) * 10.0] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    inner = np.all((grid > 0) & (grid < 50), axis=1)
    grid[inner] += rng.uniform(-1.5, 1.5, size=(int(inner.sum()), 3))
    tets = Delaunay(grid).simplices.astype(np.int64)
    flip = signed_volumes(grid, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    tets = tets[signed_volumes(grid, tets) > 1e-6]
    return FEModel.from_arrays(grid, tets)


def _squash(model: FEModel, height_mm: float) -> tuple[np.ndarray, int, int]:
    """Nodes with one interior node moved to ``height_mm`` above the opposite face of one of
    its elements, the first such move (interior nodes in order, their elements in order) that
    inverts nothing; (nodes, element, node)."""
    for node in np.flatnonzero(~model.on_boundary):
        for e in model.node_elements.of(int(node)):
            corner = int(np.flatnonzero(model.tets[e] == node)[0])
            a, b, c = model.nodes_mm[model.tets[e, OPPOSITE_FACES[corner]]]
            normal = np.cross(b - a, c - a)
            normal /= np.linalg.norm(normal)
            nodes = model.nodes_mm.copy()
            h = float(np.dot(nodes[node] - a, normal))
            nodes[node] -= (h - np.sign(h) * height_mm) * normal
            if np.all(signed_volumes(nodes, model.tets) > 0):
                return nodes, int(e), int(node)
    raise AssertionError("no node can be squashed without inverting an element")


def test_a_squashed_node_is_lifted_within_its_bound():
    model = _block()
    nodes, e, node = _squash(model, 0.08)
    assert np.all(signed_volumes(nodes, model.tets) > 0)
    before = needle_elements(nodes, model.tets, 0.5, np.radians(5.0))
    assert e in before
    movable = ~model.on_boundary
    bound = np.full(model.n_nodes, 1.5)
    out = relocate_needles(
        nodes, model.tets, model.node_elements, movable, bound, min_altitude_mm=0.5, min_dihedral_deg=5.0
    )
    after = needle_elements(out.nodes_mm, model.tets, 0.5, np.radians(5.0))
    # the squashed element is lifted, no new needle is made (Delaunay's slivers on the hull,
    # whose nodes are fixed, may stay)
    assert out.needles_before == before.size and out.needles_after == after.size < before.size
    assert e not in after and set(after) <= set(before)
    assert altitudes(out.nodes_mm, model.tets[[e]])[0] >= 0.5
    moved = np.linalg.norm(out.nodes_mm - nodes, axis=1)
    assert moved[model.on_boundary].max() == 0.0 and moved.max() <= 1.5 + 1e-12
    assert np.all(signed_volumes(out.nodes_mm, model.tets) > 0)
    # no scaled Jacobian falls below 0.8 of the smaller of its own and 0.05
    sj0, sj1 = scaled_jacobians(nodes, model.tets), scaled_jacobians(out.nodes_mm, model.tets)
    assert sj1.min() >= 0.8 * min(sj0.min(), 0.05) - 1e-12


def test_a_fixed_needle_stays_and_the_scope_limits_the_search():
    model = _block()
    nodes, e, node = _squash(model, 0.08)
    bound = np.full(model.n_nodes, 1.5)
    none_free = np.zeros(model.n_nodes, bool)
    out = relocate_needles(
        nodes, model.tets, model.node_elements, none_free, bound, min_altitude_mm=0.5, min_dihedral_deg=5.0
    )
    assert np.array_equal(out.nodes_mm, nodes) and out.needles_after == out.needles_before > 0

    def within(scope: np.ndarray):
        return relocate_needles(
            nodes,
            model.tets,
            model.node_elements,
            ~model.on_boundary,
            bound,
            min_altitude_mm=0.5,
            min_dihedral_deg=5.0,
            elements=scope,
        )

    out = within(np.zeros(0, np.int64))  # an empty scope: nothing to look at, nothing moves
    assert out.needles_before == 0 and np.array_equal(out.nodes_mm, nodes)
    out = within(np.array([e]))  # the squashed element alone: lifted, the search grows around what moved
    assert out.needles_before == 1 and altitudes(out.nodes_mm, model.tets[[e]])[0] >= 0.5
    moved = np.flatnonzero(np.any(out.nodes_mm != nodes, axis=1))
    assert node in moved or np.any(np.isin(moved, model.tets[e]))


def test_a_sliver_is_opened_to_the_dihedral_bound():
    """Four nodes of an interior element brought near one plane (a sliver: small dihedral,
    altitude above the bound) are moved apart until every dihedral reaches 5 deg."""
    model = _block(seed=9)
    interior = ~model.on_boundary
    found = None
    for e in np.flatnonzero(interior[model.tets].all(axis=1)):  # the first element that flattens validly
        corners = model.nodes_mm[model.tets[e]]
        centre = corners.mean(axis=0)
        normal = np.linalg.svd(corners - centre)[2][2]
        for keep in (0.2, 0.3, 0.4):  # this share of its thickness left
            nodes = model.nodes_mm.copy()
            nodes[model.tets[e]] = corners - np.outer((corners - centre) @ normal, normal) * (1.0 - keep)
            small = np.degrees(min_max_dihedral(nodes, model.tets[[e]])[0][0]) < 5.0
            if small and np.all(signed_volumes(nodes, model.tets) > 0):
                found = int(e), nodes
                break
        if found:
            break
    assert found is not None
    e, nodes = found
    out = relocate_needles(
        nodes,
        model.tets,
        model.node_elements,
        interior,
        np.full(model.n_nodes, 3.0),
        min_altitude_mm=0.3,
        min_dihedral_deg=5.0,
    )
    assert np.all(signed_volumes(out.nodes_mm, model.tets) > 0)
    assert np.degrees(min_max_dihedral(out.nodes_mm, model.tets[[e]])[0][0]) >= 5.0 - 1e-9
    left = needle_elements(out.nodes_mm, model.tets, 0.3, np.radians(5.0))
    assert set(left) <= set(needle_elements(nodes, model.tets, 0.3, np.radians(5.0)))


def test_the_gate_lifts_a_needle_in_a_posed_frame(tmp_path):
    """A needle made in a small female_small's sitting (a soft node pushed 0.05 mm from its
    element's opposite face) ends above the gate's posed bound (0.3 mm) in the frame's result."""
    from iavca.avatars.make import make
    from iavca.repositioning.frame import Frame
    from iavca.repositioning.pipeline import pose_frames, prepare

    rep = prepare(make(preset="female_small", resolution="small"), tmp_path)
    _, (values,) = pose_frames(rep.skeleton, "sitting")
    transforms = rep.driver.drive(values.values).transforms
    deformed = rep.deformer.deform(transforms)
    shapes = rep.assessor.shapes(deformed, transforms)
    soft = ~rep.parts.segmentation.node_is_bone & ~rep.model.on_boundary
    changed = shapes.changed
    valid = signed_volumes(deformed, rep.model.tets) > 0  # skinning leaves a few inverted before the repair
    for e in changed[np.flatnonzero(soft[rep.model.tets[changed]].all(axis=1))]:
        node = int(rep.model.tets[e, 0])
        a, b, c = deformed[rep.model.tets[e, OPPOSITE_FACES[0]]]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal)
        nodes = deformed.copy()
        h = float(np.dot(nodes[node] - a, normal))
        nodes[node] -= (h - np.sign(h) * 0.05) * normal
        if not np.any((signed_volumes(nodes, rep.model.tets) <= 0) & valid):  # nothing newly inverted
            break
    frame = Frame(nodes, rep.assessor.moved(shapes, nodes, transforms, np.array([node])), transforms)
    assert altitudes(nodes, rep.model.tets[[e]])[0] < 0.06
    below = rep.gate.needles(frame)
    assert e in below and set(below) <= set(rep.gate.needles(frame, 1.1))  # the aim's are a superset
    lifted = rep.gate.lift_needles(frame)
    assert lifted.kept
    out = lifted.frame.nodes_mm
    assert altitudes(out, rep.model.tets[[e]])[0] >= 0.3 and e not in rep.gate.needles(lifted.frame)
    assert not np.any((signed_volumes(out, rep.model.tets) <= 0) & valid)
    bone = rep.parts.segmentation.node_is_bone
    assert np.array_equal(out[bone], nodes[bone])  # bones never move
    assert np.linalg.norm(out - nodes, axis=1).max() <= rep.gate.settings.needle_move_mm + 1e-12
