"""A motion's frames carried from the frame before (iavca.repositioning.carry): the correction
turns with each node's segment, a smooth motion's frames each meet the gate's targets, and a
carried frame matches one finished from scratch within the gate's tolerances."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iavca.repositioning.carry import Correction, leading_segments, node_rotations
from iavca.repositioning.gate import SHARE_BELOW_SLACK, SOFT_VOLUME_SLACK
from iavca.skeleton.transforms import SegmentTransforms


def test_a_correction_turns_with_its_segment():
    """Laid onto the frame it came from, a correction gives that frame's positions back; onto a
    frame whose segment turned 90 deg about z, each offset turns with it (per node's segment)."""
    rng = np.random.default_rng(3)
    deformed, final = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    leading = np.array([0, 0, 1, 1])
    first = SegmentTransforms(("a", "b"), Rotation.random(2, random_state=1).as_matrix(), np.zeros((2, 3)))
    r1 = node_rotations(first, ("a", "b"), leading)
    c = Correction.of(final, deformed, r1, (0.01, 0.02))
    np.testing.assert_allclose(c.onto(deformed, r1), final, atol=1e-12)
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    second = SegmentTransforms(("b", "a"), np.stack([first.rotations[1], turn @ first.rotations[0]]), np.zeros((2, 3)))
    r2 = node_rotations(second, ("a", "b"), leading)
    moved = c.onto(deformed, r2) - deformed
    np.testing.assert_allclose(moved[:2], (final - deformed)[:2] @ turn.T, atol=1e-12)
    np.testing.assert_allclose(moved[2:], (final - deformed)[2:], atol=1e-12)
    assert not c.offsets_mm.flags.writeable and c.finished == (0.01, 0.02)
    np.testing.assert_array_equal(c.bulge_onto(r2), np.zeros((4, 3)))


@pytest.fixture(scope="module")
def walking(tmp_path_factory):
    """female_small (small) prepared, and 6 frames of the shipped walking at 25 Hz."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import motion_frames, prepare
    from iavca.skeleton.poses import named_poses

    rep = prepare(make(preset="female_small", resolution="small"), tmp_path_factory.mktemp("fit"), finishing=True)
    _, frames = motion_frames(rep.skeleton, named_poses()["walking"], end_s=0.2, rate_hz=25.0)
    return rep, [f.values for f in frames]


def test_leading_segments_follow_the_largest_weight(walking):
    rep, _ = walking
    seg = rep.parts.segmentation
    leading = leading_segments(seg)
    weights = seg.influence_weights[np.arange(len(leading)), np.argmax(seg.influence_weights, axis=1)]
    assert leading.shape == (rep.model.n_nodes,) and np.all(weights >= 1.0 / seg.influences.shape[1] - 1e-12)
    np.testing.assert_array_equal(leading[seg.node_is_bone], seg.node_segment[seg.node_is_bone])


def test_a_motions_frames_each_meet_the_targets_and_match_a_cold_start(walking):
    """Six walking frames: the first finished, the next carried (none runs the finishing
    pass's steps); every frame 0 inverted, 0 soft nodes in bone, 0 skin nodes inside the body and 0
    crossing skin triangles, its share below 0.2 and volume change within the targets or the
    gate's slack of what the finishing pass reached (the small avatar starts at 1.28 %, above
    the 1 % the standard ones meet). Each carried frame, finished from scratch instead, meets
    the same and differs from it by no more than the gate's slacks."""
    rep, values = walking
    frames = list(rep.poses(values, [f"f{k}" for k in range(len(values))], improve=True, skin_contact=True))
    assert frames[0].finishing == "full" and sum(f.finishing == "carried" for f in frames) >= 3
    first = frames[0].quality
    share_bound = max(0.01, first.share_sj_below_threshold + SHARE_BELOW_SLACK)
    volume_bound = max(0.03, abs(first.soft_volume_change) + SOFT_VOLUME_SLACK)
    for f in frames:
        q = f.quality
        assert (q.n_inverted, q.soft_nodes_inside_bone, q.skin_nodes_inside_body, q.skin_faces_crossing) == (0,) * 4
        assert q.share_sj_below_threshold <= share_bound and abs(q.soft_volume_change) <= volume_bound
        assert q.min_altitude_mm >= 0.3 and f.correction is not None
    carried = [k for k, f in enumerate(frames) if f.finishing == "carried"]
    finishing_steps = {"relax", "optimize", "volume", "smooth"}
    assert all(not finishing_steps & set(frames[k].step_seconds) for k in carried)  # no finishing pass ran
    for k in carried[:2]:
        cold = rep.pose(values[k], "cold", improve=True, skin_contact=True)
        warm = frames[k].quality
        assert cold.finishing == "full" and cold.quality.n_inverted == 0 and cold.quality.soft_nodes_inside_bone == 0
        assert abs(warm.share_sj_below_threshold - cold.quality.share_sj_below_threshold) <= SHARE_BELOW_SLACK
        assert abs(warm.soft_volume_change - cold.quality.soft_volume_change) <= SOFT_VOLUME_SLACK
        bone = rep.parts.segmentation.node_is_bone
        np.testing.assert_array_equal(frames[k].nodes_mm[bone], cold.nodes_mm[bone])  # the bones as posed
