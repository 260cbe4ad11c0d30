"""The shipped standard anatomy (both resolutions) and individual avatars made from it."""

from __future__ import annotations

import numpy as np
import pytest

from iavca.avatars import anatomy, tissues
from iavca.avatars.bodies import joint_centres, make_surface, preset
from iavca.avatars.make import cache_dir, make
from iavca.avatars.makehuman import MakeHumanAssets
from iavca.avatars.store import JOINT_SET_PREFIX, load, smoothing_materials
from iavca.cli import main
from iavca.errors import UnknownNameError
from iavca.mesh.quality import assess, signed_volumes


@pytest.fixture(scope="module")
def small_std():
    return load("small")


@pytest.fixture(scope="module")
def female_small():
    return make("female_small", resolution="small")


@pytest.mark.parametrize(
    "resolution, lo, hi, tets, share, needles",
    [
        ("small", 5_000, 15_000, (0, 100_000), 0.02, 5),  # shipped: 1.21 %; 5 elements at the chin below 0.5 mm
        # shipped: 156,865 nodes, 828,322 tets (an even skin: fewer tiny elements than the report's
        # 160,038 / 869,993), 0.004 %, smallest altitude 0.574 mm, dihedral 10.4 deg
        ("standard", 150_000, 180_000, (800_000, 950_000), 0.005, 0),
    ],
)
def test_standard_anatomy_sizes_labels_and_quality(resolution, lo, hi, tets, share, needles):
    std = load(resolution)
    model = std.model()
    assert lo <= model.n_nodes <= hi and tets[0] <= model.n_elements <= tets[1]
    names = set(model.label_names.values())
    assert len(names) >= 40
    assert {
        "Skull",
        "Femur_L",
        "Tibia_Fibula_R",
        "Intervertebral_disc",
        "Vertebrae",
        "Ribs",
        "Pelvis",
        "Brain",
        "Lung_L",
        "Liver",
        "Skin",
        "Subcutaneous_fat",
        "Muscle",
    } <= names
    q = assess(model)
    assert q.n_inverted == 0
    assert q.share_sj_below_threshold <= share
    # an explicit solver's step: no element below 0.5 mm altitude or 5 deg (the build's edge collapse)
    from iavca.mesh.metrics import needle_elements

    assert len(needle_elements(model.nodes_mm, model.tets, 0.5, np.radians(5.0))) <= needles
    assert q.min_dihedral_deg >= 5.0 and q.min_altitude_mm >= (0.5 if needles == 0 else 0.35)
    from iavca.avatars.caps import drop_caps

    assert np.count_nonzero(~drop_caps(std.nodes_mm, std.tets)) <= 20  # the build removed the flat tets on the skin
    assert std.meta["rebuild"] == f"iavca avatar build-standard --resolution {resolution}"


@pytest.mark.parametrize("resolution", ["small", "standard"])
def test_femoral_and_humeral_heads_surround_their_joint_centres(resolution):
    """The hip and shoulder centres lie inside their bone, at least 14 mm from any other tissue
    (the heads have an 18 mm radius; a coarse mesh facets them)."""
    std = load(resolution)
    model = std.model()
    ids = {v: k for k, v in model.label_names.items()}
    joints = dict(zip(std.joint_names, std.joints_mm))
    for joint, bone in (
        ("hip_l", "Femur_L"),
        ("hip_r", "Femur_R"),
        ("shoulder_l", "Humerus_L"),
        ("shoulder_r", "Humerus_R"),
    ):
        others = np.unique(model.tets[model.labels != ids[bone]])
        assert np.linalg.norm(model.nodes_mm[others] - joints[joint], axis=1).min() >= 14.0, joint


@pytest.mark.parametrize("resolution", ["small", "standard"])
def test_condyles_span_the_knee_centre_and_the_malleoli_flank_the_ankle(resolution):
    """The knee centre lies inside the femur's condyles, at least 16 mm from any other tissue
    (their radius is 22 mm), the tibia's plateau below them; the ankle centre lies midway
    between the tibia's two smaller pieces, the malleoli, one on either side of it."""
    from iavca.avatars.resolutions import resolution as resolution_of
    from iavca.mesh.model import connected_pieces

    std = load(resolution)
    model = std.model()
    ids = {v: k for k, v in model.label_names.items()}
    joints = dict(zip(std.joint_names, std.joints_mm))
    for side in "lr":
        knee, ankle = joints[f"knee_{side}"], joints[f"ankle_{side}"]
        femur, tibia = (model.labels == ids[f"{b}_{side.upper()}"] for b in ("Femur", "Tibia_Fibula"))
        assert np.linalg.norm(model.nodes_mm[np.unique(model.tets[~femur])] - knee, axis=1).min() >= 16.0
        pieces = sorted(connected_pieces(model.tets[tibia], model.n_nodes), key=len)
        assert len(pieces) == 3
        plateau = model.nodes_mm[pieces[-1]]
        space = max(16.0, resolution_of(resolution).min_knee_space_mm)  # bones.toml's space, or the resolution's
        assert np.linalg.norm(plateau - knee, axis=1).min() < 22.0 + space + 3.0  # the plateau below the condyles
        malleoli = [model.nodes_mm[p].mean(axis=0) for p in pieces[:2]]
        assert np.linalg.norm(0.5 * (malleoli[0] + malleoli[1]) - ankle) < 2.0
        across = malleoli[1] - malleoli[0]
        assert abs(across[0]) > 20.0 and np.sign(malleoli[0][0] - ankle[0]) != np.sign(malleoli[1][0] - ankle[0])


def test_skin_embedding_reproduces_the_standard_skin(small_std):
    corners = MakeHumanAssets().skin_triangles[small_std.skin_triangle]
    on_skin = np.einsum("sk,skd->sd", small_std.skin_bary, small_std.makehuman_skin_mm[corners])
    gap = np.linalg.norm(on_skin - small_std.nodes_mm[small_std.skin_nodes], axis=1)
    assert np.median(gap) < 1.0  # the coarse skin lies on the MakeHuman skin
    assert np.array_equal(np.sort(small_std.skin_nodes), small_std.model().boundary_nodes)


def test_joint_centre_nodes(small_std):
    model = small_std.model()
    sets = {ns.title[len(JOINT_SET_PREFIX) :]: ns.nodes for ns in model.node_sets}
    assert {"hip_l", "knee_r", "ankle_l", "shoulder_r", "L5_S1", "C0_C1"} <= set(sets)
    at = {name: model.nodes_mm[nodes[0]] for name, nodes in sets.items()}
    for k, name in enumerate(small_std.joint_names):
        if not name.startswith("subtalar"):  # the coarse skin leaves these two outside: nearest node
            assert np.allclose(at[name], small_std.joints_mm[k])


def test_individual_keeps_correspondence_quality_and_joints(female_small, small_std):
    assert np.array_equal(female_small.tets, small_std.tets)
    assert np.array_equal(female_small.labels, small_std.labels)
    q = assess(female_small)
    assert q.n_inverted == 0
    assert q.share_sj_below_threshold <= 0.02  # the 98 %: 1.71 % measured (bone-surface slides (2026-12-18))
    assets = MakeHumanAssets()
    surface = make_surface(preset("female_small"), assets)
    target = joint_centres(surface, assets)
    sets = {ns.title[len(JOINT_SET_PREFIX) :]: ns.nodes[0] for ns in female_small.node_sets}
    for name in ("hip_l", "knee_r", "shoulder_l", "L5_S1"):
        assert np.allclose(female_small.nodes_mm[sets[name]], target[name], atol=1e-9)
    # skin nodes where their embedding puts them on the target skin, but for a slide of at most a
    # quarter edge, except where the untangling had to free them (lips, toes): 2.5 % of them here,
    # the farthest 15.1 mm
    from iavca.avatars.individual import SKIN_SLIDE_EDGES
    from iavca.mesh.smoothing import mean_edge_lengths

    corners = assets.skin_triangles[small_std.skin_triangle]
    on_target = np.einsum("sk,skd->sd", small_std.skin_bary, surface.vertices_mm[corners])
    slide = np.linalg.norm(female_small.nodes_mm[small_std.skin_nodes] - on_target, axis=1)
    bound = 1.2 * SKIN_SLIDE_EDGES * mean_edge_lengths(female_small)[small_std.skin_nodes]
    assert slide.max() > 0.0 and np.mean(slide > bound) < 0.03 and slide.max() < 20.0
    assert np.median(slide) < 1.0  # mm
    stature = np.ptp(female_small.nodes_mm[:, 1])
    assert stature == pytest.approx(1520.0, abs=25.0)  # a coarse skin on a 1.52 m body
    volume_l = signed_volumes(female_small.nodes_mm, female_small.tets).sum() / 1e6
    assert volume_l == pytest.approx(50.0 / 1.01, rel=0.10)
    assert np.abs(female_small.nodes_mm).max() < 2000.0


def test_a_mapped_bone_keeps_its_affine_map_but_for_surface_slides(female_small, small_std):
    """The femur is mapped affinely; the quality repair slides its surface nodes along the bone
    surface (at most BONE_SLIDE_EDGES of an edge) and never moves its inner nodes."""
    from iavca.avatars.individual import BONE_SLIDE_EDGES
    from iavca.mesh.smoothing import mean_edge_lengths

    ids = {v: k for k, v in female_small.label_names.items()}
    femur = female_small.labels == ids["Femur_L"]
    nodes = np.unique(female_small.tets[femur])
    surface = np.intersect1d(nodes, female_small.tets[~femur])
    joints = np.concatenate([ns.nodes for ns in female_small.node_sets])  # set exactly onto the joint centres
    inner = np.setdiff1d(nodes, np.concatenate([surface, joints]))
    src = np.column_stack([small_std.nodes_mm[inner], np.ones(inner.size)])
    fit, *_ = np.linalg.lstsq(src, female_small.nodes_mm[inner], rcond=None)
    assert inner.size >= 8 and np.abs(src @ fit - female_small.nodes_mm[inner]).max() < 1e-6
    mapped = np.column_stack([small_std.nodes_mm[surface], np.ones(surface.size)]) @ fit
    slide = np.linalg.norm(female_small.nodes_mm[surface] - mapped, axis=1)
    bound = BONE_SLIDE_EDGES * mean_edge_lengths(female_small)[surface]
    assert 0.0 < slide.max() and np.all(slide <= 1.2 * bound)


def test_individuals_are_cached(female_small, monkeypatch):
    files = list(cache_dir().glob("female_small_small_*.npz"))
    assert len(files) == 1
    again = make("female_small", resolution="small")
    assert np.array_equal(again.nodes_mm, female_small.nodes_mm)


def test_the_package_api_is_iavca_avatars_make(female_small):
    """``iavca.avatars.make(preset=..., resolution=...)`` is the module's ``make``: the FEModel
    with its label table and the rest-pose joint centres as node sets."""
    import iavca.avatars

    model = iavca.avatars.make(preset="female_small", resolution="small")
    assert np.array_equal(model.nodes_mm, female_small.nodes_mm)
    assert len(model.label_names) >= 40 and "Femur_L" in model.label_names.values()
    assert {"hip_r", "knee_l", "shoulder_r"} <= {ns.title.removeprefix(JOINT_SET_PREFIX) for ns in model.node_sets}


def test_unknown_preset_and_resolution():
    with pytest.raises(UnknownNameError):
        make("giant", resolution="small")
    with pytest.raises(UnknownNameError):
        from iavca.avatars.resolutions import resolution

        resolution("huge")


def test_cli_make_and_show(female_small, tmp_path, capsys):
    out = tmp_path / "a.vtu"
    assert main(["avatar", "make", "--preset", "female_small", "--resolution", "small", "-o", str(out)]) == 0
    assert out.is_file() and "inverted 0" in capsys.readouterr().out
    png = tmp_path / "views.png"
    assert main(["avatar", "show", str(out), "-o", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["avatar", "make", "--preset", "nobody", "--resolution", "small", "-o", str(tmp_path / "b.vtu")]) == 1
    assert "nobody" in capsys.readouterr().err


def test_mesher_region_labels_undo_the_depth_split_and_the_labelled_regions():
    labels = np.array([1, 2, 3, 10, 54, 14, 42])  # skin, fat, muscle, skull, mediastinum, disc, lung
    assert tissues.mesher_regions(labels).tolist() == [3, 3, 3, 10, 3, 14, 42]


def test_a_resolutions_labelled_regions_are_no_smoothing_surface(model):
    """At small the spinal cord and the mandible are labelled after meshing (no meshed surface):
    the smoothing of a small avatar lets nodes cross their jagged boundaries, as it does the
    mediastinum's."""
    from iavca.avatars.store import standard_for

    small = load("small")
    avatar = small.model()
    ids = {name: label for label, name in avatar.label_names.items()}
    cord, mandible = ids["Spinal_cord"], ids["Mandible"]
    assert small.labels_only == ("Spinal_cord", "Mandible")
    assert np.any(avatar.labels == cord) and np.any(avatar.labels == mandible)
    assert standard_for(avatar) is not None and standard_for(avatar).resolution == "small"
    assert not np.any(np.isin(smoothing_materials(avatar), [cord, mandible]))
    assert tissues.mesher_regions(np.array([cord, 3]), ("Spinal_cord",)).tolist() == [3, 3]
    assert standard_for(model) is None and np.array_equal(smoothing_materials(model), model.labels)  # a foreign model


def test_labels_only_regions_take_only_soft_elements():
    from iavca.avatars.primitives import Ellipsoid

    mediastinum = anatomy.Structure("Thoracic_cavity", Ellipsoid(np.zeros(3), np.array([10.0, 5.0, 10.0])))
    heart = anatomy.Structure(
        "Heart", Ellipsoid(np.zeros(3), np.array([30.0, 30.0, 30.0]))
    )  # a surfaced tissue: ignored
    centroids = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 20.0, 0.0]])
    labels = np.array([3, 44, 3])  # muscle inside, heart inside, muscle outside
    assert anatomy.label_regions(labels, centroids, [mediastinum, heart], soft_label=3).tolist() == [54, 44, 3]
    assert tissues.labels_only_tissues() == {"Thoracic_cavity": 54}


def test_a_resolution_labels_thin_tissues_as_regions_at_least_its_minimum_radius():
    from iavca.avatars.primitives import Tube

    cord = anatomy.Structure("Spinal_cord", Tube(np.array([[0.0, 0.0, 0.0], [0.0, 100.0, 0.0]]), 4.0))
    centroids = np.array([[0.0, 50.0, 3.0], [0.0, 50.0, 7.0], [0.0, 50.0, 9.0]])
    labels = np.full(3, 3)
    assert anatomy.label_regions(labels, centroids, [cord], soft_label=3).tolist() == [
        3,
        3,
        3,
    ]  # a surfaced tissue by default
    assert anatomy.label_regions(labels, centroids, [cord], soft_label=3, also=("Spinal_cord",)).tolist() == [41, 3, 3]
    assert anatomy.label_regions(
        labels, centroids, [cord], soft_label=3, also=("Spinal_cord",), min_radius_mm=8.0
    ).tolist() == [41, 41, 3]
    assert tissues.labels_only_tissues(("Spinal_cord",)) == {"Spinal_cord": 41, "Thoracic_cavity": 54}


def test_a_resolution_naming_an_unknown_labelled_tissue_is_refused():
    from iavca.avatars.resolutions import resolution, resolutions
    from iavca.errors import InputError

    assert resolution("small").labels_only == ("Spinal_cord", "Mandible")
    table = {
        "coarse": {
            **{k: v for k, v in vars(resolution("small")).items() if k != "name"},
            "labels_only": ["Spinal_chord"],
        }
    }
    with pytest.raises(
        InputError, match="field coarse.labels_only: expected tissue names of tissues.toml, got 'Spinal_chord'"
    ):
        resolutions(table)


def test_needle_elements_are_lifted_within_the_surface_bounds(small_std):
    """A needle made in the small standard mesh (a free muscle node pushed to 0.05 mm from its
    element's opposite face) is lifted back above the bound, and so are the mesh's own (the
    chin's: the mandible's inside); joint nodes stay, no node moves farther than its bound
    (the lift's, then the relocation's), nothing inverts."""
    from iavca.avatars.individual import NEEDLE_ALTITUDE_MM, NEEDLE_RELOCATE_MM, NEEDLE_SKIN_MOVE_MM, _lift_needles
    from iavca.mesh.metrics import altitudes, needle_elements
    from iavca.mesh.smoothing import interface_nodes
    from iavca.mesh.topology import OPPOSITE_FACES

    model = small_std.model()
    bone_tet = np.isin(model.labels, small_std.bone_labels)
    bone_node = np.zeros(model.n_nodes, bool)
    bone_node[model.tets[bone_tet].ravel()] = True
    free = ~interface_nodes(model) & ~bone_node
    muscle = model.label_ids[[model.label_names[int(k)] == "Muscle" for k in model.label_ids]][0]
    e = int(np.flatnonzero((model.labels == muscle) & free[model.tets].all(axis=1))[0])
    node = int(model.tets[e, 0])
    a, b, c = model.nodes_mm[model.tets[e, OPPOSITE_FACES[0]]]
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal)
    nodes = model.nodes_mm.copy()
    height = float(np.dot(nodes[node] - a, normal))
    nodes[node] -= (height - np.sign(height) * 0.05) * normal  # 0.05 mm above the opposite face
    squashed = model.with_nodes(nodes)
    before = needle_elements(nodes, model.tets, NEEDLE_ALTITUDE_MM, np.radians(5.0))
    assert e in before
    soft_node = np.zeros(model.n_nodes, bool)
    soft_node[model.tets[~bone_tet].ravel()] = True
    lifted = _lift_needles(squashed, small_std, bone_node, bone_node & soft_node)
    after = needle_elements(lifted, model.tets, NEEDLE_ALTITUDE_MM, np.radians(5.0))
    assert e not in after and len(after) == 0
    assert altitudes(lifted, model.tets[[e]])[0] >= NEEDLE_ALTITUDE_MM
    assert np.all(signed_volumes(lifted, model.tets) > 0)
    moved = np.linalg.norm(lifted - nodes, axis=1)
    inner_bone = bone_node.copy()
    inner_bone[model.tets[~bone_tet].ravel()] = False
    assert moved[inner_bone].max() <= NEEDLE_RELOCATE_MM + 1e-9 and moved[small_std.joint_nodes].max() == 0.0
    assert moved[model.on_boundary].max() <= NEEDLE_SKIN_MOVE_MM + NEEDLE_RELOCATE_MM + 1e-9
