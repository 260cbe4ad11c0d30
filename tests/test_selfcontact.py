"""Skin-to-skin contact: crossing skin triangles found (iavca.mesh.overlap), the skin kept out of
the body by the relaxation (iavca.mesh.selfcontact, Gate.separate_skin) and crossings mended
node by node (uncross_skin)."""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType

import numpy as np
import pytest
from conftest import block_mesh

from iavca.anatomy.parts import Parts
from iavca.examples import figure9
from iavca.mesh import kernels
from iavca.mesh.model import FEModel
from iavca.mesh.overlap import Overlap, crossing_faces, crossing_skin_faces, skin_inside_body
from iavca.mesh.quality import assess, scaled_jacobians
from iavca.mesh.selfcontact import uncross_skin
from iavca.plugins import create_deformer
from iavca.repositioning.frame import Frame
from iavca.repositioning.gate import Gate
from iavca.repositioning.pose_quality import PoseAssessor
from iavca.repositioning.relaxation import InteriorRelaxer


def _crossing_exhaustively(nodes: np.ndarray, faces: np.ndarray) -> set[tuple[int, int]]:
    """Every pair of triangles sharing no node tested by the narrow phase alone."""
    out = set()
    for i in range(len(faces)):
        for j in range(i + 1, len(faces)):
            if not set(faces[i]) & set(faces[j]) and kernels._triangles_cross(nodes, faces[i], faces[j]):
                out.add((i, j))
    return out


def test_two_triangles_crossing_are_found_and_touching_or_apart_ones_are_not():
    nodes = np.array(
        [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [2.0, 2.0, -3.0], [3.0, 2.0, 4.0], [2.0, 3.0, 4.0]]
    )
    assert crossing_faces(nodes, np.array([[0, 1, 2], [3, 4, 5]])).tolist() == [[0, 1]]
    apart = nodes.copy()
    apart[3:, 2] += 5.0  # the second triangle lifted clear of the first's plane
    assert crossing_faces(apart, np.array([[0, 1, 2], [3, 4, 5]])).size == 0
    # sharing a corner: not a crossing, whatever the rest does (a folded pair of neighbours)
    assert crossing_faces(nodes, np.array([[0, 1, 2], [0, 4, 5]])).size == 0


def test_the_binned_search_finds_what_an_exhaustive_one_finds_also_with_huge_triangles():
    """Random triangles of a few millimetres in a 60 mm box, plus three spanning the box (a
    broken pose's: tested against all, not binned): the same pairs as testing every pair."""
    rng = np.random.default_rng(3)
    centres = rng.uniform(0.0, 60.0, (300, 1, 3))
    nodes = (centres + rng.normal(0.0, 4.0, (300, 3, 3))).reshape(-1, 3)
    faces = np.arange(900).reshape(300, 3)
    huge = rng.uniform(-20.0, 80.0, (9, 3))
    nodes, faces = np.vstack([nodes, huge]), np.vstack([faces, 900 + np.arange(9).reshape(3, 3)])
    found = crossing_faces(nodes, faces)
    expected = _crossing_exhaustively(nodes, faces)
    assert len(expected) > 50 and any(j >= 300 for _, j in expected)
    assert set(map(tuple, found.tolist())) == expected and np.all(found[:, 0] < found[:, 1])


def _two_blocks(shift_mm: float) -> tuple[FEModel, np.ndarray]:
    """Two 20 mm blocks 30 mm apart along x at rest, the second moved ``shift_mm`` along -x."""
    xyz, tets = block_mesh(2, spacing=10.0)
    model = FEModel.from_arrays(np.vstack([xyz, xyz + [30.0, 0.0, 0.0]]), np.vstack([tets, tets + len(xyz)]))
    moved = model.nodes_mm.copy()
    moved[len(xyz) :] += [-shift_mm, 3.7, 2.9]
    return model, moved


def test_the_quality_report_counts_the_body_overlapping_itself():
    model, moved = _two_blocks(13.3)  # 3.3 mm into each other
    apart = assess(model)
    assert (apart.skin_nodes_inside_body, apart.skin_faces_crossing) == (0, 0)
    report = assess(model.with_nodes(moved))
    assert report.skin_nodes_inside_body == skin_inside_body(model, moved).size == 8
    assert report.skin_faces_crossing == len(crossing_skin_faces(model, moved)) > 0
    assert "skin nodes inside the body / skin triangle pairs crossing" in report.format_table()


def test_uncrossing_moves_the_corners_of_a_shallow_overlap_apart_without_inverting():
    """Two blocks 1 mm into each other: the corners of their facing sides move (each within
    its bound) until no skin triangle crosses another and no skin node is inside the other
    block; every element keeps a positive shape."""
    model, moved = _two_blocks(11.0)
    assert len(crossing_skin_faces(model, moved)) and skin_inside_body(model, moved).size
    done = uncross_skin(
        moved,
        model.boundary_faces,
        model.tets,
        model.node_elements,
        np.ones(model.n_nodes, bool),
        np.full(model.n_nodes, 5.0),
        min_altitude_mm=0.3,
        min_dihedral_deg=2.0,
    )
    assert done.crossing_before > 0 and done.crossing_after == 0 and done.moved_nodes > 0
    assert len(crossing_skin_faces(model, done.nodes_mm)) == 0 and skin_inside_body(model, done.nodes_mm).size == 0
    assert np.linalg.norm(done.nodes_mm - moved, axis=1).max() <= 5.0 + 1e-9
    assert scaled_jacobians(done.nodes_mm, model.tets).min() > 0.0


def test_a_crease_pinched_to_a_z_is_parted_by_two_corners_at_once(monkeypatch):
    """The running's armpit at standard (male_average, the motion's first frame after the
    contact relaxation; cut out within 30 mm, data/pinched_crease.npz): two skin triangles one
    or two triangles apart cross in a crease pinched to a Z. No corner moved alone parts them;
    two moved at once do, keeping every element's shape and the needle bounds."""
    from iavca.mesh import selfcontact
    from iavca.mesh.metrics import needle_elements

    data = np.load(Path(__file__).parent / "data" / "pinched_crease.npz")
    nodes, faces = data["nodes_mm"], data["skin_faces"].astype(np.int64)
    model = FEModel.from_arrays(nodes, data["tets"])
    assert len(crossing_faces(nodes, faces)) == 1
    args = (nodes, faces, model.tets, model.node_elements, data["movable"], data["max_move_mm"])
    bounds = {"min_altitude_mm": 0.3, "min_dihedral_deg": 2.0}
    monkeypatch.setattr(selfcontact, "UNCROSS_PAIR_MAX", 0)  # one corner at a time only
    alone = uncross_skin(*args, **bounds)
    assert (alone.crossing_after, alone.moved_nodes) == (1, 0)
    monkeypatch.undo()
    done = uncross_skin(*args, **bounds)
    assert (done.crossing_before, done.crossing_after, done.moved_nodes) == (1, 0, 2)
    assert len(crossing_faces(done.nodes_mm, faces)) == 0
    moved = np.linalg.norm(done.nodes_mm - nodes, axis=1)
    assert np.count_nonzero(moved) == 2 and np.all(moved <= data["max_move_mm"] + 1e-9)
    assert scaled_jacobians(done.nodes_mm, model.tets).min() > 0.0
    before = set(needle_elements(nodes, model.tets, 0.3, np.radians(2.0)).tolist())
    assert set(needle_elements(done.nodes_mm, model.tets, 0.3, np.radians(2.0)).tolist()) <= before


@pytest.fixture(scope="module")
def folded_bar():
    """The report's Figure 9 bar bent to 150 deg by dual-quaternion skinning and repaired, its
    joint 5 mm off the bar's axis towards the inside of the bend: the inner sides of the two
    arms sink into each other (the gate, its assessor and the repaired frame)."""
    bar = figure9.build()
    model = bar.model.with_nodes(bar.model.nodes_mm - [0.0, 5.0, 0.0])
    seg = bar.segmentation
    parts = Parts(
        seg.element_part,
        tuple(seg.part_names[k] for k in sorted(seg.part_names)),
        MappingProxyType({}),
        seg,
        np.where(seg.element_part == 2, 0, -1),  # the transitional part is the joint's band
    )
    assessor = PoseAssessor.fit(model, seg)
    gate = Gate.fit(model, parts, assessor)
    transforms = figure9.bend(150.0)
    deformed = create_deformer("dqs").fit(model, seg, bar.rig).deform(transforms)
    frame = Frame(deformed, assessor.shapes(deformed, transforms), transforms)
    repaired = gate.repair(frame)
    return gate, assessor, Frame(repaired, assessor.shapes(repaired, transforms), transforms)


def test_a_bar_bent_onto_itself_overlaps_and_the_relaxation_alone_does_not_part_it(folded_bar):
    gate, _, frame = folded_bar
    model = gate.model
    assert np.all(frame.scaled_jacobians > 0.0)
    assert skin_inside_body(model, frame.nodes_mm).size > 50 and len(crossing_skin_faces(model, frame.nodes_mm)) > 100
    soft = ~gate.parts.segmentation.node_is_bone
    relaxed = InteriorRelaxer.fit(model, soft).relax(frame.nodes_mm, obstacles=gate.obstacles(frame))
    assert skin_inside_body(model, relaxed).size > 50  # without the skin as an obstacle it stays


def test_the_skin_contact_parts_the_fold_and_keeps_every_other_target(folded_bar):
    gate, assessor, frame = folded_bar
    result = gate.separate_skin(frame)
    assert result.kept
    q = assessor.assess(result.frame.nodes_mm, frame.transforms, shapes=result.frame.shapes, overlap=True)
    assert (q.skin_nodes_inside_body, q.skin_faces_crossing) == (0, 0)
    assert Overlap.of(gate.model, result.frame.nodes_mm).nodes(gate.model.boundary_faces).size == 0
    before = assessor.assess(frame.nodes_mm, frame.transforms, shapes=frame.shapes)
    assert q.n_inverted == 0 and q.soft_nodes_inside_bone == 0
    assert q.share_sj_below_threshold <= before.share_sj_below_threshold + 0.001
    assert abs(q.soft_volume_change) <= 0.03 < abs(before.soft_volume_change)  # the skinned fold was +4.3 %
    assert q.bone_rigidity_error_mm < 1e-9


def test_nothing_overlapping_is_left_as_it_is(folded_bar):
    gate, assessor, _ = folded_bar
    rest = gate.model.nodes_mm
    transforms = figure9.bend(0.0)
    frame = Frame(rest, assessor.shapes(rest, transforms), transforms)
    result = gate.separate_skin(frame)
    assert not result.kept and result.frame.nodes_mm is frame.nodes_mm
    assert result.frame.overlap.inside.size == 0 and len(result.frame.overlap.pairs) == 0  # counted, for the record


def test_the_overlap_counted_where_nodes_moved_is_the_whole_count(folded_bar):
    """Overlap.after (only near the moved nodes) gives what Overlap.of gives over the whole body,
    for moves that open the fold, deepen it and shift nodes far from it."""
    gate, _, frame = folded_bar
    model, rng = gate.model, np.random.default_rng(11)
    before = Overlap.of(model, frame.nodes_mm)
    assert before.inside.size > 50 and len(before.pairs) > 100
    skin = model.boundary_nodes
    for count, step_mm in ((40, 4.0), (200, 2.0), (5, 12.0), (len(skin), 1.0)):
        after_mm = frame.nodes_mm.copy()
        moved = rng.choice(skin, count, replace=False)
        after_mm[moved] += rng.uniform(-step_mm, step_mm, (count, 3))
        expected, got = Overlap.of(model, after_mm), before.after(model, frame.nodes_mm, after_mm)
        np.testing.assert_array_equal(got.inside, expected.inside)
        np.testing.assert_array_equal(got.pairs, expected.pairs)
    assert before.after(model, frame.nodes_mm, frame.nodes_mm.copy()) is before  # nothing moved


def test_the_bone_test_of_some_nodes_is_the_whole_test_restricted_to_them(folded_bar):
    gate, assessor, _ = folded_bar
    soft = np.flatnonzero(~gate.parts.segmentation.node_is_bone)
    x, axis = gate.model.nodes_mm.copy(), np.array([0.0, -5.0, 0.0])  # at rest: the bars lie on y = -5
    near = soft[np.all(np.abs(x[soft, 1:] - axis[1:]) < 25.0, axis=1) & (np.abs(x[soft, 0]) > 45.0)]
    x[near[::2]] = axis + (x[near[::2]] - axis) * [1.0, 0.3, 0.3]  # half of those beside a bone pushed in
    transforms = figure9.bend(0.0)
    pushed = Frame(x, assessor.shapes(x, transforms), transforms)
    everywhere = gate.in_bone(pushed)
    assert everywhere.size > 10
    subset = np.random.default_rng(3).choice(soft, soft.size // 3, replace=False)
    np.testing.assert_array_equal(gate.in_bone(pushed, subset), np.intersect1d(everywhere, subset))


def test_a_small_sitting_ends_with_no_skin_in_the_body_and_the_flag_leaves_it_out(tmp_path):
    """female_small (small) sitting, the finishing pass as for any pose: with the skin contact
    no skin node inside the body and no skin triangles crossing (174 skin nodes overlapping
    before it), every other target as without it; without it (``skin_contact=False``) they stay."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare

    rep = prepare(make(preset="female_small", resolution="small"), tmp_path)
    values = pose_frames(rep.skeleton, "sitting")[1][0].values
    without = rep.pose(values, "sitting", improve=True, skin_contact=False)
    parted = rep.pose(values, "sitting", improve=True)
    assert without.quality.skin_nodes_inside_body > 20 and without.quality.skin_faces_crossing > 20
    assert "skin" not in without.step_seconds and "skin" in parted.step_seconds
    q = parted.quality
    assert (q.skin_nodes_inside_body, q.skin_faces_crossing) == (0, 0)
    assert q.n_inverted == 0 and q.soft_nodes_inside_bone == 0 and abs(q.soft_volume_change) <= 0.03
    assert q.share_sj_below_threshold <= without.quality.share_sj_below_threshold + 0.001
    assert q.min_altitude_mm >= 0.3 and q.min_dihedral_deg >= 2.0
    bone = rep.parts.segmentation.node_is_bone
    np.testing.assert_array_equal(parted.nodes_mm[bone], without.nodes_mm[bone])


def test_a_motions_frames_get_the_skin_contact_unless_fast(tmp_path):
    """A motion's frames get the skin contact by default and not with ``fast``
    (``finishing_on``): female_small (small) sitting as a motion's frame (6 skin nodes inside,
    41 pairs crossing after its repair), parted."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import finishing_on, pose_frames, prepare

    assert finishing_on() and not finishing_on(fast=True) and finishing_on(True, fast=True)
    rep = prepare(make(preset="female_small", resolution="small"), tmp_path)
    values = pose_frames(rep.skeleton, "sitting")[1][0].values
    plain, parted = (next(rep.poses([values], ["f"], skin_contact=asked)) for asked in (False, True))
    assert plain.quality.skin_nodes_inside_body + plain.quality.skin_faces_crossing > 0
    assert (parted.quality.skin_nodes_inside_body, parted.quality.skin_faces_crossing) == (0, 0)
    assert parted.quality.n_inverted == 0 and parted.quality.soft_nodes_inside_bone == 0


def test_a_small_squats_fold_is_parted_with_its_volume_given_back(tmp_path):
    """female_small (small) squatting: the zone's relaxation parts the fold of belly and thighs
    but squeezes the parted tissue past a round's bounds; the fold's volume restoration and
    optimization (``skin_contact_fold_rounds``, :meth:`Gate.restore_fold`) give the volume back
    with the fold's skin kept apart: no skin node inside the body and no skin triangles
    crossing, every other target as the pose had it. Without them (0 rounds) the round is
    dropped and over a hundred skin nodes stay inside."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare
    from iavca.repositioning.settings import GateSettings

    avatar = make(preset="female_small", resolution="small")
    plain = prepare(avatar, tmp_path / "plain", settings=GateSettings(skin_contact_fold_rounds=0))
    rep = prepare(avatar, tmp_path / "folds")
    values = pose_frames(rep.skeleton, "squatting")[1][0].values
    left = plain.pose(values, "squatting", improve=True).quality
    q = rep.pose(values, "squatting", improve=True).quality
    assert left.skin_nodes_inside_body > 100 and left.skin_faces_crossing > 100
    assert (q.skin_nodes_inside_body, q.skin_faces_crossing) == (0, 0)
    assert q.n_inverted == 0 and q.soft_nodes_inside_bone == 0 and abs(q.soft_volume_change) <= 0.03
    assert q.share_sj_below_threshold <= left.share_sj_below_threshold + 0.001
    assert q.min_altitude_mm >= 0.3 and q.min_dihedral_deg >= 2.0
