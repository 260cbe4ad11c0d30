"""The as-rigid-as-possible relaxation of the soft tissue's interior (iavca.repositioning.relaxation)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import interior_free, make_model
from scipy.spatial.transform import Rotation

from iavca.repositioning.frame import Frame
from iavca.repositioning.gate import Gate
from iavca.repositioning.relaxation import InteriorRelaxer, nearest_rotations
from iavca.repositioning.settings import GateSettings


def test_nearest_rotations_match_the_svd_also_for_inverted_matrices():
    rng = np.random.default_rng(0)
    f = np.concatenate(
        [
            np.eye(3) + 0.4 * rng.normal(size=(500, 3, 3)),
            rng.normal(size=(500, 3, 3)),
            np.zeros((1, 3, 3)) + np.diag([1.0, 1.0, 0.0]),
        ]
    )
    u, _, vt = np.linalg.svd(f)
    u[:, :, 2] *= np.sign(np.linalg.det(u @ vt))[:, None]
    expected = u @ vt
    r = nearest_rotations(f)
    assert np.abs(r - expected).max() < 1e-9
    assert np.allclose(np.linalg.det(r), 1.0) and np.allclose(r @ np.transpose(r, (0, 2, 1)), np.eye(3))


def test_a_rigid_motion_is_left_as_it_is():
    model = make_model(5, jitter=0.1)
    relaxer = InteriorRelaxer.fit(model, interior_free(model))
    moved = model.nodes_mm @ Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix().T + np.array([10.0, -4.0, 2.5])
    np.testing.assert_allclose(relaxer.relax(moved), moved, atol=1e-9)


def test_a_squeezed_interior_relaxes_back_to_its_rest_shape_and_the_rest_stays():
    """With the boundary where it was at rest, the rest positions are the energy's only
    minimum: randomly displaced interior nodes go back to them; fixed nodes are untouched."""
    model = make_model(5, jitter=0.1)
    free = interior_free(model)
    rng = np.random.default_rng(1)
    squeezed = model.nodes_mm.copy()
    squeezed[free] += rng.uniform(-2.0, 2.0, (int(free.sum()), 3))
    relaxed = InteriorRelaxer.fit(model, free).relax(squeezed, iterations=30)
    assert np.array_equal(relaxed[~free], squeezed[~free])
    assert (
        np.abs(relaxed[free] - model.nodes_mm[free]).max()
        < 1e-6 * np.abs(squeezed[free] - model.nodes_mm[free]).max() + 1e-9
    )


def test_nothing_free_changes_nothing():
    model = make_model(3)
    relaxer = InteriorRelaxer.fit(model, np.zeros(model.n_nodes, bool))
    assert np.array_equal(relaxer.relax(model.nodes_mm), model.nodes_mm)


@pytest.fixture(scope="module")
def sitting(tmp_path_factory):
    """male_average (small) sitting after the repair: (repositioner, positions, shapes, transforms)."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare

    rep = prepare(make(preset="male_average", resolution="small"), tmp_path_factory.mktemp("sit"))
    _, frames = pose_frames(rep.skeleton, "sitting")
    transforms = rep.mapper.map(rep.skeleton.forward_kinematics(frames[0].values)).transforms
    repaired = rep.pose(frames[0].values, "sitting", skin_contact=False)
    return rep, repaired.nodes_mm, rep.assessor.shapes(repaired.nodes_mm, transforms), transforms


def _relax(rep, nodes, shapes, transforms):
    """(positions, shapes) after the gate's relaxation step (the frame given when not kept)."""
    result = rep.gate.relax(Frame(nodes, shapes, transforms))
    return result.frame.nodes_mm, result.frame.shapes


def test_the_finishing_pass_keeps_a_relaxation_only_when_it_is_better(sitting):
    """The repaired sitting relaxed (and repaired again where that inverted elements): fewer
    elements below 0.2, none inverted, no soft node pushed into bone, bones where they were;
    the relaxer frees no bone node, no node between two materials and of the skin only that
    of the transition regions."""
    rep, nodes, shapes, transforms = sitting
    relaxed, after = _relax(rep, nodes, shapes, transforms)
    below = rep.assessor.sj_threshold
    n_before, n_after = (np.count_nonzero(s.scaled_jacobians < below) for s in (shapes, after))
    assert n_after < n_before and np.all(
        after.scaled_jacobians > 0
    )  # measured: 2,897 -> 2,673 of 66,186 (2,885 with the skin held)
    assert rep.assessor.bone_test.count(relaxed, transforms) == rep.assessor.bone_test.count(nodes, transforms)
    bone = rep.parts.segmentation.node_is_bone
    assert np.array_equal(relaxed[bone], nodes[bone])
    free = rep.gate.relaxation_free_
    assert not bone[free].any() and free.sum() == rep.gate.interior_relaxer_.free.size
    faces, _, other = rep.gate.interfaces_
    assert not free[faces[other >= 0]].any()
    skin = np.zeros(rep.model.n_nodes, bool)
    skin[rep.model.boundary_nodes] = True
    transition = np.zeros(rep.model.n_nodes, bool)
    transition[rep.model.tets[rep.parts.element_region >= 0]] = True
    assert free[skin].any() and not free[skin & ~transition].any()
    assert not np.isin(rep.gate.tissue_relaxer_.free, rep.model.boundary_nodes).any()


def test_soft_nodes_pushed_into_bone_are_held_and_the_tissue_relaxed_again(sitting, monkeypatch):
    """A relaxation that leaves a soft node inside bone is redone with that node and its
    neighbours held where they were; one that keeps pushing nodes into bone is dropped."""
    rep, nodes, shapes, transforms = sitting
    test = rep.assessor.bone_test
    real = test.inside
    victim = int(
        np.flatnonzero(rep.gate.relaxation_free_ & ~np.isin(np.arange(rep.model.n_nodes), rep.model.boundary_nodes))[0]
    )

    def moved_victim_inside(positions, *args):  # the victim counts as in bone wherever it moved
        found = real(positions, *args)
        return np.union1d(found, [victim]) if np.any(positions[victim] != nodes[victim]) else found

    monkeypatch.setattr(test, "inside", moved_victim_inside)
    relaxed, after = _relax(rep, nodes, shapes, transforms)
    assert relaxed is not nodes and np.array_equal(relaxed[victim], nodes[victim])
    assert np.count_nonzero(after.scaled_jacobians < 0.2) < np.count_nonzero(shapes.scaled_jacobians < 0.2)

    monkeypatch.setattr(
        test,
        "inside",
        lambda positions, *args: (
            np.union1d(real(positions, *args), [victim]) if positions is not nodes else real(positions, *args)
        ),
    )
    relaxed, after = _relax(rep, nodes, shapes, transforms)
    assert relaxed is nodes and after is shapes


def test_a_held_try_that_pushes_another_node_is_tried_again_holding_both(sitting, monkeypatch, caplog):
    """The first try pushes one node into bone; the try holding it pushes another: a third try
    holds both (``HOLD_TRIES``) and is kept, both nodes where they were, the skin still free."""
    import logging

    rep, nodes, shapes, transforms = sitting
    test = rep.assessor.bone_test
    real = test.inside
    interior = np.flatnonzero(
        rep.gate.relaxation_free_ & ~np.isin(np.arange(rep.model.n_nodes), rep.model.boundary_nodes)
    )
    first, second = int(interior[0]), int(interior[-1])

    def pushed_in_turn(positions, *args):  # the first counts wherever it moved; the second only once the first is held
        found = real(positions, *args)
        if np.any(positions[first] != nodes[first]):
            return np.union1d(found, [first])
        return np.union1d(found, [second]) if np.any(positions[second] != nodes[second]) else found

    monkeypatch.setattr(test, "inside", pushed_in_turn)
    with caplog.at_level(logging.INFO, logger="iavca.repositioning.gate"):
        relaxed, after = _relax(rep, nodes, shapes, transforms)
    assert np.array_equal(relaxed[[first, second]], nodes[[first, second]])
    assert np.count_nonzero(after.scaled_jacobians < 0.2) < np.count_nonzero(shapes.scaled_jacobians < 0.2)
    tries = [r.getMessage() for r in caplog.records if "elements below" in r.getMessage()]
    assert len(tries) == 3 and "with 2 pushed nodes held" in tries[2] and tries[2].endswith("(kept)")


def test_a_first_try_that_pushes_many_nodes_into_bone_is_not_repaired(sitting, monkeypatch, caplog):
    """More than ``GateSettings().unrepaired_pushed_above`` soft nodes in bone straight after the first
    relaxation: its repair is skipped and the try holding them follows (kept, them unmoved)."""
    import logging

    rep, nodes, shapes, transforms = sitting
    test = rep.assessor.bone_test
    real = test.inside
    interior = np.flatnonzero(
        rep.gate.relaxation_free_ & ~np.isin(np.arange(rep.model.n_nodes), rep.model.boundary_nodes)
    )
    near = np.argsort(np.linalg.norm(nodes[interior] - nodes[interior[0]], axis=1), kind="stable")
    victims = np.sort(interior[near[: GateSettings().unrepaired_pushed_above + 1]])  # one compact patch

    def moved_victims_inside(positions, *args):
        return np.union1d(real(positions, *args), victims[np.any(positions[victims] != nodes[victims], axis=1)])

    monkeypatch.setattr(test, "inside", moved_victims_inside)
    repairs = []
    original = Gate.repaired
    monkeypatch.setattr(Gate, "repaired", lambda self, *a: repairs.append(len(caplog.records)) or original(self, *a))
    with caplog.at_level(logging.INFO, logger="iavca.repositioning.gate"):
        relaxed, after = _relax(rep, nodes, shapes, transforms)
    messages = [r.getMessage() for r in caplog.records]
    assert "dropped unrepaired" in messages[0] and any(
        f"with {victims.size} pushed nodes held" in m and m.endswith("(kept)") for m in messages
    )
    # only the held try was repaired (once, or again with the nodes round what it left inverted put back)
    assert np.array_equal(relaxed[victims], nodes[victims]) and repairs and min(repairs) >= 1
    assert np.count_nonzero(after.scaled_jacobians < 0.2) < np.count_nonzero(shapes.scaled_jacobians < 0.2)


def test_a_frame_with_few_newly_poor_elements_is_not_relaxed(sitting):
    rep, _, _, transforms = sitting
    rest = rep.model.nodes_mm
    shapes = rep.assessor.rest_shapes
    nodes, kept = _relax(rep, rest, shapes, transforms)
    assert nodes is rest and kept is shapes


def test_the_smoothing_pass_keeps_held_nodes_where_they_are(sitting):
    """``improve_frame(hold=...)``: what the finishing pass holds when a smoothing pushed it
    into bone stays, the rest is smoothed as before."""
    from iavca.repositioning.repair import improve_frame

    rep, nodes, shapes, _ = sitting
    posed = rep.model.with_nodes(nodes)
    free = improve_frame(posed, rep.parts, rep.gate.edges_mm_, rep.gate.interfaces_)
    moved = np.flatnonzero(np.any(free != nodes, axis=1))
    assert moved.size > 100
    hold = moved[::2]
    held = improve_frame(posed, rep.parts, rep.gate.edges_mm_, rep.gate.interfaces_, hold=hold)
    assert np.array_equal(held[hold], nodes[hold])
    assert np.any(held[moved[1::2]] != nodes[moved[1::2]])


def test_what_the_repair_leaves_inverted_is_put_back_and_repaired_again(sitting, monkeypatch):
    """An element the repair after a relaxation leaves inverted: the nodes within one ring of
    it go back to where the relaxation started and the repair runs again."""
    import dataclasses

    rep, nodes, shapes, transforms = sitting
    free = rep.gate.relaxation_free_
    element = int(np.flatnonzero(free[rep.model.tets].all(axis=1))[0])
    real = Gate.repaired
    calls = []

    def first_leaves_one_inverted(self, frame, obstacles=None):
        out = real(self, frame, obstacles)
        calls.append(frame.nodes_mm.copy())
        if len(calls) == 1:
            sj = out.shapes.scaled_jacobians.copy()
            sj[element] = -0.5
            out = Frame(out.nodes_mm, dataclasses.replace(out.shapes, scaled_jacobians=sj), out.transforms)
        return out

    monkeypatch.setattr(Gate, "repaired", first_leaves_one_inverted)
    frame = Frame(nodes, shapes, transforms)
    trial = rep.gate._relax_try(rep.gate.interior_relaxer_, frame, rep.gate.obstacles(frame), "").frame.shapes
    back = rep.model.nodes_within(rep.model.tets[[element]], 1)
    assert len(calls) == 2
    assert np.array_equal(calls[1][back], nodes[back]) and not np.array_equal(calls[0][back], nodes[back])
    assert np.all(trial.scaled_jacobians > 0.0)


def test_the_relaxation_gets_the_posed_bones_as_obstacles(sitting):
    """The pose's obstacles find no node inside at the positions they are made for, find a
    soft node planted inside a bone and give it a plane it is on the inner side of; the
    relaxation with them leaves no soft node inside a bone that was not."""
    rep, nodes, shapes, transforms = sitting
    obstacles = rep.gate.obstacles(Frame(nodes, shapes, transforms))
    assert obstacles.inside(nodes).size == 0
    bone = rep.parts.segmentation.node_is_bone
    deep = np.setdiff1d(np.flatnonzero(bone), rep.gate.bone_surface_.nodes)
    inner = deep[np.argmax(obstacles.distances_mm(nodes, deep))]  # the bone node farthest from its surface
    soft = int(np.flatnonzero(rep.gate.relaxation_free_)[0])
    planted = nodes.copy()
    planted[soft] = nodes[inner] + 0.01
    assert soft in obstacles.inside(planted)
    normal, offset = obstacles.planes(planted, np.array([soft]))
    assert normal[0] @ planted[soft] < offset[0]
    relaxed = rep.gate.interior_relaxer_.relax(nodes, obstacles=obstacles)
    test = rep.assessor.bone_test
    assert np.setdiff1d(test.inside(relaxed, transforms), test.inside(nodes, transforms)).size == 0


def test_a_soft_node_left_inside_a_bone_is_taken_out_by_the_relaxation(sitting):
    """A free soft node the frame already has inside a bone (as skinning and the repair leave
    a few in a squat) is one the obstacles keep out: the relaxation ends with it outside."""
    rep, nodes, shapes, transforms = sitting
    frame = Frame(nodes, shapes, transforms)
    free = np.flatnonzero(rep.gate.relaxation_free_)
    obstacles = rep.gate.obstacles(frame)
    distance, nearest = obstacles.nearest(nodes, free)
    soft, k = int(free[np.argmin(distance)]), int(nearest[np.argmin(distance)])
    planted = nodes.copy()
    planted[soft] = obstacles.points[k] - 1.0 * obstacles.normals[k]  # 1 mm under the bone's surface
    test = rep.assessor.bone_test
    assert soft in test.inside(planted, transforms)
    planted_frame = Frame(planted, rep.assessor.shapes(planted, transforms), transforms)
    assert soft in rep.gate.obstacles(planted_frame).inside(planted)
    relaxed = rep.gate.interior_relaxer_.relax(planted, obstacles=rep.gate.obstacles(planted_frame))
    assert soft not in test.inside(relaxed, transforms)


def test_the_optimization_pass_raises_poor_elements_moving_only_its_free_nodes_within_their_bound(sitting):
    """``optimize_frame`` on the repaired sitting: fewer elements below their aim, none
    inverted, no fixed or held node moved, none farther than OPTIMIZE_EDGES of its edge length,
    no soft node newly inside bone."""
    from iavca.repositioning.repair import optimize_frame

    rep, nodes, shapes, transforms = sitting
    posed = rep.model.with_nodes(nodes)
    fixed = ~rep.gate.relaxation_free_
    aim = rep.gate.optimize_target_
    out = optimize_frame(
        posed,
        rep.model.nodes_mm,
        rep.gate.edges_mm_,
        fixed,
        aim,
        sj=shapes.scaled_jacobians,
        obstacles=rep.gate.obstacles(Frame(nodes, shapes, transforms)),
    )
    after = rep.assessor.shapes(out, transforms).scaled_jacobians
    assert np.count_nonzero(after < aim) < np.count_nonzero(shapes.scaled_jacobians < aim)
    assert after.min() > 0 and np.array_equal(out[fixed], nodes[fixed])
    assert (np.linalg.norm(out - nodes, axis=1) <= GateSettings().optimize_edges * rep.gate.edges_mm_ + 1e-9).all()
    test = rep.assessor.bone_test
    assert np.setdiff1d(test.inside(out, transforms), test.inside(nodes, transforms)).size == 0
    moved = np.flatnonzero(np.any(out != nodes, axis=1))
    hold = moved[::2]
    held = optimize_frame(
        posed, rep.model.nodes_mm, rep.gate.edges_mm_, fixed, aim, sj=shapes.scaled_jacobians, hold=hold
    )
    assert np.array_equal(held[hold], nodes[hold]) and np.any(held[moved[1::2]] != nodes[moved[1::2]])


def test_a_finishing_step_that_pushes_a_node_into_bone_is_kept_with_it_put_back_or_run_holding_it(sitting, monkeypatch):
    """A step moving many nodes, one of them counted as pushed into bone: kept with that node
    where it was when that inverts nothing; when it would invert an element, run again with the
    node held."""
    rep, nodes, shapes, transforms = sitting
    frame = Frame(nodes, shapes, transforms)
    free = np.flatnonzero(rep.gate.relaxation_free_)
    victim, others = int(free[0]), free[1:200]
    calls = []

    def step(hold):
        calls.append(hold.copy())
        out = nodes.copy()
        out[others] += 0.01
        if victim not in hold:
            out[victim] += 0.01
        return out, ()

    real = Gate.pushed_into_bone
    monkeypatch.setattr(
        Gate,
        "pushed_into_bone",
        lambda self, a, b: (
            np.union1d(real(self, a, b), [victim])
            if np.any(b.nodes_mm[victim] != a.nodes_mm[victim])
            else real(self, a, b)
        ),
    )
    after = rep.gate.holding_pushed(step, frame, "a step").frame.nodes_mm
    assert len(calls) == 1 and np.array_equal(after[victim], nodes[victim]) and np.all(after[others] != nodes[others])

    calls.clear()
    real_moved = Gate.moved

    def put_back_inverts(self, start, after):  # positions with the victim back where it was count as inverted
        out = real_moved(self, start, after)
        if (
            np.array_equal(after[victim], start.nodes_mm[victim])
            and np.any(after[others] != start.nodes_mm[others])
            and not calls[-1].size
        ):
            import dataclasses

            sj = out.shapes.scaled_jacobians.copy()
            sj[0] = -1.0
            out = Frame(out.nodes_mm, dataclasses.replace(out.shapes, scaled_jacobians=sj), out.transforms)
        return out

    monkeypatch.setattr(Gate, "moved", put_back_inverts)
    after = rep.gate.holding_pushed(step, frame, "a step").frame.nodes_mm
    assert len(calls) == 2 and victim in calls[1] and np.array_equal(after[victim], nodes[victim])


def test_the_relaxers_factor_is_built_by_the_first_pose_that_relaxes(tmp_path):
    """``prepare(finishing=True)`` builds what every finishing pass needs, not the interior
    relaxer's factor: a standing pose does not relax (too few elements newly poor) and leaves
    it unbuilt; ``finishing="relaxation"`` builds it too."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare

    model = make(preset="female_small", resolution="small")
    rep = prepare(model, tmp_path / "finishing", finishing=True)
    built = vars(rep.gate)
    assert "volume_restorer_" in built and "bone_surface_" in built and "interior_relaxer_" not in built
    standing = rep.pose(pose_frames(rep.skeleton, "standing")[1][0].values, "standing", improve=True)
    assert "relax" in standing.step_seconds and "interior_relaxer_" not in vars(rep.gate)
    assert "interior_relaxer_" in vars(prepare(model, tmp_path / "relaxation", finishing="relaxation").gate)
