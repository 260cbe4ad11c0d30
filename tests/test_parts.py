"""Re-segmentation into repositioning parts and joint centres from bone geometry."""

from __future__ import annotations

import numpy as np
import pytest

from iavca import FEModel
from iavca.anatomy.joint_centres import joint_centres_from_bones, sphere_fit
from iavca.anatomy.parts import rename_labels, segment
from iavca.avatars.store import load
from iavca.cli import main
from iavca.errors import InputError
from iavca.io import read_model
from iavca.mesh.model import connected_pieces

# one piece per spinal level, each its own body; the two hemithoraces' ribs; each tibia's shaft
# and its two malleoli (one body)
MULTI_PIECE = {"Vertebrae", "Intervertebral_disc", "Ribs", "Tibia_Fibula_L", "Tibia_Fibula_R"}


@pytest.fixture(scope="module")
def small():
    std = load("small")
    return std, std.model(), dict(zip(std.joint_names, std.joints_mm))


@pytest.fixture(scope="module")
def parts(small):
    _, model, joints = small
    return segment(model, joints)


def _components(tets: np.ndarray, n: int) -> int:
    return len(connected_pieces(tets, n))


def test_the_figure_7_parts(parts):
    names = set(parts.names)
    for side in "LR":
        for p in (
            "Clavicle",
            "Scapula",
            "Humerus",
            "Radius_Ulna",
            "Hand_bones",
            "Femur",
            "Tibia_Fibula",
            "Patella",
            "Foot_bones",
            "UpperArm",
            "LowerArm",
            "Hand",
            "UpperLeg",
            "LowerLeg",
            "Foot",
            "Toes",
            "Shoulder",
            "Elbow",
            "Wrist",
            "Knee",
            "Ankle",
            "Mtp",
        ):
            assert f"{p}_{side}" in names  # the report's Figure 7 parts, and the toes and their joint
    assert {
        "Intervertebral_disc",
        "Mandible",
        "Skull",
        "Teeth",
        "Vertebrae",
        "Ribs",
        "Pelvis",
        "Head",
        "Neck",
        "Chest",
        "Abdomen",
        "Hip",
    } <= names
    assert len(names) == 56  # Figure 7's 52, the toes and the mtp joints' regions
    counts = parts.counts()
    assert all(c > 0 for c in counts.values())
    assert sum(counts.values()) == len(parts.element_part)


def test_invariants(small, parts):
    _, model, _ = small
    seg = parts.segmentation
    bone_parts = [k for k, n in enumerate(parts.names) if parts.part_kind[n] == "bone"]
    bone_nodes = np.unique(model.tets[np.isin(parts.element_part, bone_parts)])
    assert seg.node_is_bone[bone_nodes].all() and seg.node_is_bone.sum() == bone_nodes.size
    assert not np.any(seg.node_is_bone & (seg.node_region >= 0))
    for k in bone_parts:  # one rigid body per bone part (per piece for the spine)
        name = parts.names[k]
        nodes = np.unique(model.tets[parts.element_part == k])
        if name not in MULTI_PIECE or name.startswith("Tibia_Fibula"):
            assert len(np.unique(seg.node_segment[nodes])) == 1, name
        if name not in MULTI_PIECE:
            assert _components(model.tets[parts.element_part == k], model.n_nodes) == 1, name
    assert _components(model.tets[parts.element_part == parts.names.index("Vertebrae")], model.n_nodes) == 24
    for side in "LR":  # shaft and malleoli
        assert (
            _components(model.tets[parts.element_part == parts.names.index(f"Tibia_Fibula_{side}")], model.n_nodes) == 3
        )
    assert _components(model.tets[parts.element_part == parts.names.index("Intervertebral_disc")], model.n_nodes) == 25
    ribs = parts.names.index("Ribs")
    assert _components(model.tets[parts.element_part == ribs], model.n_nodes) == 2  # left and right, one body (thorax)
    assert len(np.unique(seg.node_segment[np.unique(model.tets[parts.element_part == ribs])])) == 1
    regions = {r.name: r for r in seg.regions}
    joints = {f"{j}_{s}" for j in ("Hip", "Knee", "Ankle", "Mtp", "Shoulder", "Elbow", "Wrist") for s in "LR"}
    levels = {f"spine_{lv}" for lv in ("L5_S1", "L4_L5", "L3_L4", "L2_L3", "L1_L2", "T12_L1", "C7_T1", "C0_C1")}
    assert set(regions) == joints | levels
    assert (regions["spine_T12_L1"].parent, regions["spine_T12_L1"].child) == ("lumbar1", "thorax")
    knee = regions["Knee_L"]
    assert (knee.parent, knee.child) == ("femur_l", "tibia_l") and knee.lower_mm < 0 < knee.upper_mm
    w = seg.skinning_weights(model.nodes_mm)[1]
    assert np.allclose(w.sum(axis=1), 1.0) and w.min() >= 0.0


def test_joint_centres_from_bones_within_5_mm(small):
    std, model, truth = small
    found, nearest = joint_centres_from_bones(model)
    assert set(found) == set(truth)
    errors = {k: float(np.linalg.norm(found[k] - truth[k])) for k in truth}
    assert max(errors.values()) <= 5.0, errors
    assert all(np.linalg.norm(model.nodes_mm[nearest[k]] - found[k]) < 20.0 for k in found)


def _tets_at(centres: list, sizes: list) -> FEModel:
    """One tet of label 1 ("Tibia_Fibula_L") at each centre, of the given edge length."""
    unit = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) - 0.25
    nodes = np.vstack([np.asarray(c) + s * unit for c, s in zip(centres, sizes)])
    tets = np.arange(len(nodes)).reshape(-1, 4)
    return FEModel.from_arrays(nodes, tets, np.ones(len(tets), np.int32), label_names={1: "Tibia_Fibula_L"})


def test_ankle_between_the_malleoli_and_its_error():
    model = _tets_at([[0.0, 100.0, 0.0], [-15.0, 0.0, 4.0], [15.0, -4.0, -4.0]], [40.0, 5.0, 5.0])  # shaft, malleoli
    rules = {"ankle_l": {"between_pieces": "Tibia_Fibula_L"}}
    found, _ = joint_centres_from_bones(model, rules)
    assert np.allclose(found["ankle_l"], [0.0, -2.0, 0.0])
    with pytest.raises(InputError, match="3 pieces") as err:
        joint_centres_from_bones(_tets_at([[0.0, 100.0, 0.0], [-15.0, 0.0, 4.0]], [40.0, 5.0]), rules)
    assert err.value.actual == "2 pieces"


def test_a_tibia_without_separate_malleoli_takes_the_cap_rule(small):
    """A model whose tibia is one piece (its malleoli relabelled as muscle here) gets the ankle
    from the rule's ``otherwise``: the distal tibial cap moved along the bone."""
    _, model, _ = small
    ids = {v: k for k, v in model.label_names.items()}
    labels = model.labels.copy()
    tibia = np.flatnonzero(labels == ids["Tibia_Fibula_L"])
    pieces = connected_pieces(model.tets[tibia], model.n_nodes)
    shaft = max(pieces, key=len)
    labels[tibia[~np.all(np.isin(model.tets[tibia], shaft), axis=1)]] = ids["Muscle"]
    one_piece = FEModel.from_arrays(model.nodes_mm, model.tets, labels, label_names=model.label_names)
    cap = {"cap": "Tibia_Fibula_L", "end": "lower", "along_mm": 20.0}
    found, _ = joint_centres_from_bones(one_piece, {"ankle_l": {"between_pieces": "Tibia_Fibula_L", "otherwise": cap}})
    assert np.allclose(found["ankle_l"], joint_centres_from_bones(one_piece, {"ankle_l": cap})[0]["ankle_l"])


def test_sphere_fit_is_exact_on_a_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 3))
    pts = np.array([1.0, -2.0, 3.0]) + 7.5 * d / np.linalg.norm(d, axis=1, keepdims=True)
    centre, radius = sphere_fit(pts)
    assert np.allclose(centre, [1.0, -2.0, 3.0]) and radius == pytest.approx(7.5)


def test_foreign_mesh_renumbered_without_correspondence(small, parts, tmp_path):
    """A relabelled, renumbered mesh with no joint-centre nodes: joint centres from its bones,
    label names through a map file, and (almost) the same parts element by element."""
    _, model, _ = small
    rng = np.random.default_rng(1)
    node_perm = rng.permutation(model.n_nodes)  # new index -> old index
    new_of_old = np.empty_like(node_perm)
    new_of_old[node_perm] = np.arange(model.n_nodes)
    elem_perm = rng.permutation(model.n_elements)
    foreign_names = {k: f"TISSUE_{v.upper()}" for k, v in model.label_names.items()}
    foreign = FEModel.from_arrays(
        model.nodes_mm[node_perm],
        new_of_old[model.tets[elem_perm]],
        model.labels[elem_perm] + 100,
        label_names={k + 100: v for k, v in foreign_names.items()},
    )
    map_file = tmp_path / "labels.toml"
    map_file.write_text("[labels]\n" + "".join(f'"{v}" = "{model.label_names[k]}"\n' for k, v in foreign_names.items()))
    foreign_file = tmp_path / "foreign.vtu"
    from iavca.io import write_model

    write_model(foreign, foreign_file)
    out = tmp_path / "parts.k"
    report = tmp_path / "parts.json"
    assert (
        main(["segment", str(foreign_file), "--label-map", str(map_file), "-o", str(out), "--json", str(report)]) == 0
    )
    import json

    saved = json.loads(report.read_text())
    assert saved["joint_centres_from"] == "bone geometry" and len(saved["joint_centre_node_ids"]) == 24
    deck = read_model(out)
    assert len(deck.label_names) == 56
    got = np.array([deck.label_names[int(p)] for p in deck.labels])
    want = np.array(parts.names)[parts.element_part][elem_perm]
    assert np.mean(got == want) > 0.97
    renamed = rename_labels(foreign, {v: model.label_names[k] for k, v in foreign_names.items()})
    assert set(renamed.label_names.values()) == set(model.label_names.values())


def test_embedded_avatars_carry_the_standard_parts(small, parts, avatar_cache):
    from iavca.anatomy.joint_centres import avatar_joints
    from iavca.anatomy.parts import parts_for
    from iavca.avatars.make import make

    avatar = make("female_small", resolution="small")
    carried = parts_for(avatar, avatar_joints(avatar)[0])
    assert np.array_equal(carried.element_part, parts.element_part)
    assert len(list((avatar_cache / "parts").glob("parts_small_*.npz"))) == 1  # the standard's parts, cached
    again = parts_for(avatar, avatar_joints(avatar)[0])  # from the cache
    assert np.array_equal(again.element_part, carried.element_part) and np.array_equal(
        again.element_region, carried.element_region
    )
    assert again.names == carried.names
    knee = {r.name: r for r in carried.segmentation.regions}["Knee_L"]
    assert not np.allclose(knee.origin_mm, {r.name: r for r in parts.segmentation.regions}["Knee_L"].origin_mm)


def test_the_toes_follow_the_models_mtp_angle(tmp_path):
    """Standing with the right toes dorsiflexed 45 deg (``mtp_angle_r``) against 0: the right
    Toes part outside its Mtp band moves as the toes segment turns, the right foot outside its
    bands and the whole left foot stay where they were."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare

    rep = prepare(make(preset="female_small", resolution="small"), tmp_path)
    parts, seg = rep.parts, rep.parts.segmentation
    _, (standing,) = pose_frames(rep.skeleton, "standing")
    flat, bent = dict(standing.values), dict(standing.values, mtp_angle_r=np.radians(45.0))
    poses = [rep.driver.drive(values).transforms for values in (flat, bent)]
    x0, x1 = (rep.deformer.deform(t) for t in poses)

    def nodes_of(part: str) -> np.ndarray:
        k = parts.names.index(part)
        return np.setdiff1d(np.unique(rep.model.tets[parts.element_part == k]), np.flatnonzero(seg.node_region >= 0))

    toes, foot, left = nodes_of("Toes_R"), nodes_of("Foot_R"), nodes_of("Toes_L")
    assert toes.size and foot.size and left.size
    i = poses[1].names.index("toes_r")
    turn = poses[1].rotations[i] @ poses[0].rotations[i].T  # the toes' turn between the poses
    assert np.isclose(np.degrees(np.arccos((np.trace(turn) - 1) / 2)), 45.0, atol=1e-6)
    moved = x1[toes] - x1[toes].mean(axis=0)
    np.testing.assert_allclose(moved, (x0[toes] - x0[toes].mean(axis=0)) @ turn.T, atol=1e-6)  # rigidly, as the toes
    assert np.linalg.norm(x1[toes] - x0[toes], axis=1).max() > 10.0
    np.testing.assert_allclose(x1[foot], x0[foot], atol=1e-9)
    np.testing.assert_allclose(x1[left], x0[left], atol=1e-9)
