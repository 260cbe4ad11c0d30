"""The bones as obstacles (iavca.mesh.contact) in the relaxation and in the repair."""

from __future__ import annotations

import numpy as np
from conftest import inside_exhaustively, interior_free, make_model
from scipy.spatial import cKDTree

from iavca.mesh.contact import BoneSurface, Obstacles, Planes
from iavca.mesh.quality import scaled_jacobians
from iavca.mesh.smoothing import interface_nodes
from iavca.mesh.untangling import untangle_region
from iavca.repositioning.relaxation import InteriorRelaxer


def plane_obstacle(axis: int, at_mm: float, n_nodes: int, margin_mm: float = 0.5, sign: float = 1.0) -> Obstacles:
    """The half-space ``sign * (x[axis] - at_mm) < 0`` as an obstacle: its surface sampled every
    2.5 mm over 0-50 mm, normals ``sign`` along ``axis``, every node's margin ``margin_mm``."""
    u, v = np.meshgrid(np.arange(0.0, 50.01, 2.5), np.arange(0.0, 50.01, 2.5))
    others = [k for k in range(3) if k != axis]
    points = np.zeros((u.size, 3))
    points[:, axis] = at_mm
    points[:, others[0]], points[:, others[1]] = u.ravel(), v.ravel()
    normals = np.zeros_like(points)
    normals[:, axis] = sign

    def inside(x: np.ndarray) -> np.ndarray:
        return np.flatnonzero(sign * (x[:, axis] - at_mm) < 0.0)

    return Obstacles(points, normals, cKDTree(points), np.full(n_nodes, margin_mm), inside)


def test_the_bone_surface_faces_outwards_and_holds_the_bones_outer_nodes():
    model = make_model(5, jitter=0.1)
    is_bone = np.zeros(model.n_nodes, bool)
    is_bone[model.tets[model.labels == 3]] = True
    bone_tets = model.tets[is_bone[model.tets].all(axis=1)]  # the bone, as the bone test takes it
    surface = BoneSurface.of(model, is_bone)
    corners = model.nodes_mm[surface.faces]
    centre = corners.mean(axis=1)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    step = 0.2
    assert inside_exhaustively(centre - step * normal, model.nodes_mm, bone_tets).all()
    assert not inside_exhaustively(centre + step * normal, model.nodes_mm, bone_tets).any()
    assert np.array_equal(surface.nodes, np.unique(surface.faces))
    assert is_bone[surface.nodes].all() and surface.nodes.size < is_bone.sum()  # the bone has inner nodes too


def test_planes_lie_at_the_nearest_surface_node_a_margin_out():
    model = make_model(5)
    bone_tets = model.tets[model.labels == 3]
    is_bone = np.zeros(model.n_nodes, bool)
    is_bone[bone_tets] = True
    x_min = model.nodes_mm[is_bone, 0].min()  # the bone block's face towards the fat: x = 20
    obstacles = BoneSurface.of(model, is_bone).posed(
        model.nodes_mm, np.full(model.n_nodes, 0.5), lambda x: np.zeros(0, np.int64)
    )
    probe = np.flatnonzero(np.all(np.isclose(model.nodes_mm, [x_min - 10.0, 20.0, 30.0]), axis=1))
    normals, offsets = obstacles.planes(model.nodes_mm, probe)
    np.testing.assert_allclose(normals, [[-1.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(offsets, [-x_min + 0.5])
    np.testing.assert_allclose(obstacles.distances_mm(model.nodes_mm, probe), [10.0])


def test_the_relaxation_keeps_free_nodes_out_of_an_obstacle_sliding_on_it():
    """The block moved down by 15 mm: without contact its interior follows rigidly and a layer
    of nodes ends 5 mm below the floor z = 0; with the floor as an obstacle every free node stays
    above it by the margin, those that touched it lying on it, the rest above."""
    model = make_model(5, jitter=0.1)
    free = interior_free(model)
    relaxer = InteriorRelaxer.fit(model, free)
    moved = model.nodes_mm - [0.0, 0.0, 15.0]
    floor = plane_obstacle(2, 0.0, model.n_nodes)
    assert (relaxer.relax(moved)[free, 2] < -4.0).any()
    relaxed = relaxer.relax(moved, iterations=20, obstacles=floor)
    z = relaxed[free, 2]
    assert z.min() >= 0.5 - 1e-9
    touching = np.isclose(z, 0.5, atol=1e-6)
    assert touching.sum() >= 16 and (z[~touching] > 0.5 + 1e-3).all()
    assert np.array_equal(relaxed[~free], moved[~free])
    assert scaled_jacobians(relaxed, model.tets).min() > 0


def test_the_relaxation_holds_at_most_the_contacts_it_is_given():
    """The floor test's block with room for 4 contacts: the nodes beyond them are left where
    the relaxation puts them (some below the floor), as the pipeline's check then finds them."""
    model = make_model(5, jitter=0.1)
    free = interior_free(model)
    relaxer = InteriorRelaxer.fit(model, free)
    moved = model.nodes_mm - [0.0, 0.0, 15.0]
    floor = plane_obstacle(2, 0.0, model.n_nodes)
    held_all = relaxer.relax(moved, iterations=20, obstacles=floor)
    few = relaxer.relax(moved, iterations=20, obstacles=floor, max_contacts=4)
    assert held_all[free, 2].min() >= 0.5 - 1e-9
    kept_out = np.flatnonzero(np.isclose(few[free, 2], 0.5, atol=1e-6))
    assert 1 <= kept_out.size <= 4 and (few[free, 2] < 0.0).any()


def test_an_obstacle_nothing_touches_changes_nothing():
    model = make_model(5, jitter=0.1)
    relaxer = InteriorRelaxer.fit(model, interior_free(model))
    moved = model.nodes_mm.copy()
    moved[interior_free(model)] += np.random.default_rng(3).uniform(-2.0, 2.0, (int(interior_free(model).sum()), 3))
    floor = plane_obstacle(2, -100.0, model.n_nodes)
    assert np.array_equal(relaxer.relax(moved, iterations=5, obstacles=floor), relaxer.relax(moved, iterations=5))


def test_the_repair_untangles_without_crossing_an_obstacle(knot):
    """Untangled freely, the knot's node goes back near x = 20; with the half-space x < 26 as
    an obstacle it untangles outside it, past at least half the margin (the penalty is stiff,
    not exact: measured 0.43 of the 0.5 mm)."""
    rest, posed, centre = knot
    fixed = interface_nodes(posed)
    bound = np.full(posed.n_nodes, 12.0)
    free_result = untangle_region(posed, rest.nodes_mm, fixed, bound)
    assert free_result.nodes_mm[centre, 0] < 26.0
    wall = plane_obstacle(0, 26.0, posed.n_nodes, margin_mm=0.5)
    result = untangle_region(posed, rest.nodes_mm, fixed, bound, obstacles=wall, edges_mm=np.full(posed.n_nodes, 10.0))
    assert result.inverted_after == 0 and scaled_jacobians(result.nodes_mm, posed.tets).min() > 0
    assert result.nodes_mm[centre, 0] >= 26.0 + 0.25
    assert np.array_equal(result.nodes_mm[fixed], posed.nodes_mm[fixed])


def test_the_repair_keeps_a_node_on_the_outer_side_of_a_fixed_plane(knot):
    """A fixed plane for the knot's node (the skin of a parted fold keeps its contact planes so)
    holds it as the bone's plane does: x >= 26.5, past at least half of what the free untangling
    would cross; a plane naming a fixed node changes nothing."""
    rest, posed, centre = knot
    fixed = interface_nodes(posed)
    bound, edges = np.full(posed.n_nodes, 12.0), np.full(posed.n_nodes, 10.0)
    plane = Planes(np.array([centre]), np.array([[1.0, 0.0, 0.0]]), np.array([26.5]))
    result = untangle_region(posed, rest.nodes_mm, fixed, bound, planes=plane, edges_mm=edges)
    assert result.inverted_after == 0 and scaled_jacobians(result.nodes_mm, posed.tets).min() > 0
    assert result.nodes_mm[centre, 0] >= 26.5 - 0.25
    pinned = np.flatnonzero(fixed)[:1]
    on_fixed = Planes(pinned, np.array([[1.0, 0.0, 0.0]]), np.array([1e3]))
    np.testing.assert_array_equal(
        untangle_region(posed, rest.nodes_mm, fixed, bound, planes=on_fixed, edges_mm=edges).nodes_mm,
        untangle_region(posed, rest.nodes_mm, fixed, bound).nodes_mm,
    )


def test_the_repairs_penalty_gradient_matches_finite_differences(knot):
    from iavca.mesh.untangling import _ContactPenalty

    rest, posed, centre = knot
    wall = plane_obstacle(0, 26.0, posed.n_nodes, margin_mm=0.5)
    free = np.array([centre])
    penalty = _ContactPenalty(wall, None, posed.nodes_mm, free, np.full(posed.n_nodes, 10.0))
    x = np.array([[25.0, 9.0, 23.0]])  # 1.5 mm past the plane
    grad = np.zeros_like(x)
    value = penalty.add_to(x, grad)
    assert value > 0
    h = 1e-6
    numeric = [
        (
            penalty.add_to(x + h * e.reshape(1, 3), np.zeros_like(x))
            - penalty.add_to(x - h * e.reshape(1, 3), np.zeros_like(x))
        )
        / (2 * h)
        for e in np.eye(3)
    ]
    np.testing.assert_allclose(grad.ravel(), numeric, rtol=1e-6)
    assert penalty.add_to(np.array([[30.0, 9.0, 23.0]]), np.zeros_like(x)) == 0.0
