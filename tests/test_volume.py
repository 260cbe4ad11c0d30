"""The soft-tissue volume restoration after skinning (iavca.repositioning.volume)."""

from __future__ import annotations

import numpy as np
import pytest

from iavca.mesh.metrics import vertex_normals
from iavca.mesh.quality import volumes_and_scaled_jacobians
from iavca.repositioning.volume import GUARD_SJ


@pytest.fixture(scope="module")
def squatting(tmp_path_factory):
    """male_average (small) squatting after the repair: (repositioner, positions, scaled Jacobians)."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare

    rep = prepare(make(preset="male_average", resolution="small"), tmp_path_factory.mktemp("squat"))
    _, frames = pose_frames(rep.skeleton, "squatting")
    repaired = rep.pose(frames[0].values, "squatting", skin_contact=False)
    sj = volumes_and_scaled_jacobians(repaired.nodes_mm, rep.model.tets, np.arange(len(rep.model.tets)))[1]
    return rep, repaired.nodes_mm, sj


def _soft_volume(rep, nodes):
    soft = ~rep.parts.segmentation.node_is_bone[rep.model.tets].all(axis=1)
    return volumes_and_scaled_jacobians(nodes, rep.model.tets, np.flatnonzero(soft))[0].sum()


def test_skin_normals_point_out_of_a_block(model):
    normals = vertex_normals(model.nodes_mm, model.boundary_faces)
    centre = model.nodes_mm.mean(axis=0)
    skin = model.boundary_nodes
    assert np.allclose(np.linalg.norm(normals[skin], axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", normals[skin], model.nodes_mm[skin] - centre) > 0)
    inner = np.setdiff1d(np.arange(model.n_nodes), skin)
    assert not np.any(normals[inner])


def test_restoration_gives_back_the_volume_squatting_lost(squatting):
    """The squat's hip and lumbar bands lose volume; the restoration gives most of it back by
    moving skin and the tissue below it, never a bone node, and leaves no element worse than
    its guard allows (none inverted)."""
    rep, nodes, sj = squatting
    rest, before = _soft_volume(rep, rep.model.nodes_mm), _soft_volume(rep, nodes)
    restored = rep.gate.volume_restorer_.restore(nodes, sj)
    after = _soft_volume(rep, restored.nodes_mm)
    assert before / rest - 1 < -0.025  # what skinning lost (measured: -3.3 %)
    assert abs(after / rest - 1) < 0.4 * abs(before / rest - 1)  # measured: -1.4 %
    bone = rep.parts.segmentation.node_is_bone
    np.testing.assert_array_equal(restored.nodes_mm[bone], nodes[bone])
    new_sj = volumes_and_scaled_jacobians(restored.nodes_mm, rep.model.tets, np.arange(len(sj)))[1]
    worse = (new_sj < sj) & (new_sj < np.minimum(GUARD_SJ, 0.5 * sj))
    assert not worse.any() and np.all(new_sj > 0)
    hips = {z.name: z for z in restored.zones if z.name.startswith("Hip")}
    assert set(hips) == {"Hip_L", "Hip_R"}
    for zone in hips.values():
        assert zone.before_mm3 < zone.after_mm3 <= 0.0 and 0.0 < zone.offset_mm <= 20.0
    moved = np.flatnonzero(np.any(restored.nodes_mm != nodes, axis=1))
    zone_nodes = np.unique(np.concatenate([z.nodes for z in rep.gate.volume_restorer_.zones]))
    assert np.isin(moved, zone_nodes).all()


def test_a_frame_that_kept_its_volume_is_left_alone(squatting):
    rep = squatting[0]
    rest = rep.model.nodes_mm
    restored = rep.gate.volume_restorer_.restore(rest, rep.assessor.rest_shapes.scaled_jacobians)
    assert restored.zones == () and np.array_equal(restored.nodes_mm, rest)


def test_restoration_is_deterministic(squatting):
    rep, nodes, sj = squatting
    a = rep.gate.volume_restorer_.restore(nodes, sj)
    b = rep.gate.volume_restorer_.restore(nodes, sj)
    assert np.array_equal(a.nodes_mm, b.nodes_mm) and a.zones == b.zones


def test_the_offset_size_gives_the_lost_volume_exactly():
    """A block whose middle band (a transition region between two segments) is squeezed along
    its axis: the zone's elements gain exactly what the band lost (the volume is a cubic in
    the offset size, solved exactly), bone nodes stay, and only the zone's nodes move."""
    from conftest import make_model

    from iavca.anatomy.segmentation import Segmentation, TransitionRegion
    from iavca.repositioning.volume import VolumeRestorer

    model = make_model(6)  # 60 mm cube of 10 mm Kuhn cubes: skin layer, fat (x < 30), bone (x > 30)
    bone = np.zeros(model.n_nodes, bool)
    bone[np.unique(model.tets[model.labels == 3])] = True
    z = model.nodes_mm[:, 2]
    in_band = (np.abs(z - 30.0) < 15.0) & ~bone
    segmentation = Segmentation(
        ("a", "b"),
        np.zeros(model.n_nodes, int),
        bone,
        np.where(in_band, 0, -1),
        (TransitionRegion("band", "a", "b", np.array([30.0, 30.0, 30.0]), np.array([0.0, 0.0, 1.0]), -15.0, 15.0),),
    )
    element_region = np.where(in_band[model.tets].all(axis=1), 0, -1)
    restorer = VolumeRestorer.fit(model, segmentation, element_region)
    (zone,) = restorer.zones
    squeezed = model.nodes_mm.copy()
    squeezed[in_band, 2] = 30.0 + 0.9 * (z[in_band] - 30.0)
    everything = np.arange(len(model.tets))
    volumes, sj = volumes_and_scaled_jacobians(squeezed, model.tets, everything)
    assert sj.min() > 0.1
    loss = zone.rest_mm3 - volumes[zone.elements].sum()
    assert loss > 0.02 * zone.rest_mm3
    restored = restorer.restore(squeezed, sj)
    gained = (
        volumes_and_scaled_jacobians(restored.nodes_mm, model.tets, zone.touched)[0].sum() - volumes[zone.touched].sum()
    )
    assert gained == pytest.approx(loss, rel=1e-9)
    (change,) = restored.zones
    assert (
        change.name == "band"
        and change.before_mm3 == pytest.approx(-loss)
        and change.before_mm3 < change.after_mm3
        and change.offset_mm > 0
    )
    np.testing.assert_array_equal(restored.nodes_mm[bone], squeezed[bone])
    moved = np.flatnonzero(np.any(restored.nodes_mm != squeezed, axis=1))
    assert moved.size and np.isin(moved, zone.nodes).all()


def test_nodes_asked_to_hold_stay_and_the_skin_around_them_fades(squatting):
    """``hold``: the nodes given stay where they are (the pipeline holds those a restoration
    pushed into bone) and the skin's offset fades to nothing around them (within TAPER_MM)."""
    from iavca.repositioning.volume import TAPER_MM

    rep, nodes, sj = squatting
    free = rep.gate.volume_restorer_.restore(nodes, sj)
    skin = rep.model.boundary_nodes
    moved = skin[np.linalg.norm(free.nodes_mm[skin] - nodes[skin], axis=1) > 1.0]
    hold = moved[:5]
    held = rep.gate.volume_restorer_.restore(nodes, sj, hold)
    np.testing.assert_array_equal(held.nodes_mm[hold], nodes[hold])
    near = skin[np.linalg.norm(nodes[skin][:, None] - nodes[hold][None], axis=2).min(axis=1) < 0.2 * TAPER_MM]
    assert (
        np.linalg.norm(held.nodes_mm[near] - nodes[near], axis=1).max()
        < np.linalg.norm(free.nodes_mm[near] - nodes[near], axis=1).max()
    )
