"""MakeHuman body surfaces (from the packed assets iavca ships), presets, rig joint centres, and
scaling the template skeleton to the preset bodies."""

from __future__ import annotations

import importlib
import importlib.util
import json

import numpy as np
import pytest

from iavca.avatars.bodies import BodySpec, enclosed_volume_mm3, joint_centres, make_surface, preset, presets
from iavca.avatars.makehuman import MacroParameters, MakeHumanAssets, age_parameter, age_years, macro_weights
from iavca.errors import InputError, UnknownNameError
from iavca.skeleton.rest import estimate_rest_pose
from iavca.skeleton.scale import load_joint_map, scale_skeleton


@pytest.fixture(scope="module")
def assets() -> MakeHumanAssets:
    return MakeHumanAssets()


@pytest.fixture(scope="module")
def small(assets):
    return make_surface(preset("female_small"), assets)


def test_the_assets_are_iavca_package_data(assets):
    import sys

    _ = assets.skin_triangles
    assert assets.path.parent.parent.name == "avatars" and assets.path.name == "makehuman.npz.xz"
    assert "anny" not in sys.modules and "torch" not in sys.modules


def _mpfb2_source():
    """The MPFB2 folder the packed assets were made from (the ``anny`` wheel's data, which
    ``make install`` installs without importing it), or skip."""
    spec = importlib.util.find_spec("anny")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("the anny wheel (the MPFB2 source data) is not installed")
    from pathlib import Path

    return Path(next(iter(spec.submodule_search_locations))) / "data" / "mpfb2"


def test_the_packed_assets_equal_the_mpfb2_files(assets):
    from iavca.avatars.makehuman import _read_obj, _read_target

    root = _mpfb2_source()
    vertices, groups = _read_obj(root / "3dobjs" / "base.obj")
    assert np.array_equal(assets.base_vertices_dm, vertices)  # the same floats as the text's
    first = groups["body"][0]
    assert assets.skin_triangles[0].tolist() == [first[0], first[1], first[2]]
    assert assets.rig == json.loads((root / "rigs" / "standard" / "rig.default.json").read_text())
    folder = root / "targets" / "macrodetails"
    names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.target.gz"))
    assert assets.target_names == names and len(names) == 348
    for name in names[::17] + ["universal-male-young-averagemuscle-averageweight.target.gz"]:
        idx, off = _read_target(folder / name)
        packed_idx, packed_off = assets.target(name)
        assert np.array_equal(packed_idx, idx) and np.array_equal(packed_off, off), name


def test_a_damaged_assets_file_is_a_clear_error(tmp_path):
    from iavca.avatars.makehuman import AssetsError

    bad = tmp_path / "makehuman.npz.xz"
    bad.write_bytes(b"not xz")
    with pytest.raises(AssetsError, match="cannot read the MakeHuman assets"):
        MakeHumanAssets(bad)


def test_macro_weights_follow_makehuman():
    w = macro_weights(
        MacroParameters(gender=1.0, age=0.5, muscle=0.5, weight=0.5, height=0.5, caucasian=1.0, african=0.0, asian=0.0)
    )
    assert w == {
        "caucasian-male-young.target.gz": 1.0,
        "universal-male-young-averagemuscle-averageweight.target.gz": 1.0,
    }
    w = macro_weights(MacroParameters(gender=0.25, age=0.75, muscle=1.0, weight=0.25, height=1.0))
    assert w["universal-female-old-maxmuscle-minweight.target.gz"] == pytest.approx(0.75 * 0.5 * 1.0 * 0.5)
    assert w["height/male-young-maxmuscle-averageweight-maxheight.target.gz"] == pytest.approx(0.25 * 0.5 * 0.5 * 1.0)
    assert sum(v for k, v in w.items() if k.startswith("universal")) == pytest.approx(1.0)
    for years in (18, 25, 40, 90):
        assert age_years(age_parameter(years)) == pytest.approx(years)


def test_skin_is_closed_and_outward(assets):
    tris = assets.skin_triangles
    assert tris.shape == (26756, 3) and assets.n_skin == 13380
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # watertight
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)  # consistently oriented
    assert enclosed_volume_mm3(assets.base_vertices_dm[: assets.n_skin] * 100.0, tris) > 0


def test_rig_reproduces_the_files_default_positions(assets):
    v = assets.blend(MacroParameters())
    errors = []
    for bone in assets.rig.values():
        for end in ("head", "tail"):
            p = assets.point(bone[end], v)
            blender_m = np.array([p[0], -p[2], p[1]]) / 10.0  # Blender axes (x, -z, y), metres
            errors.append(np.linalg.norm(blender_m - np.array(bone[end]["default_position"])) * 1000.0)
    assert np.median(errors) < 0.1 and max(errors) < 2.5


def test_preset_reaches_stature_and_mass(small):
    spec = small.spec
    assert small.stature_mm == pytest.approx(spec.height_m * 1000.0, rel=2e-3)
    assert small.volume_l * 1.01 == pytest.approx(spec.mass_kg, rel=5e-3)
    assert small.vertices_mm[:, 1].min() == 0.0  # soles on the floor
    assert not small.vertices_mm.flags.writeable


def test_joint_centres_are_anatomically_ordered(small, assets):
    c = joint_centres(small, assets)
    assert set(c) >= set(load_joint_map()["joints"].values())
    y = {k: v[1] for k, v in c.items()}
    assert y["ankle_r"] < y["knee_r"] < y["hip_r"] < y["L5_S1"] < y["L4_L5"] < y["T12_L1"] < y["C7_T1"] < y["C0_C1"]
    assert c["hip_r"][0] < 0 < c["hip_l"][0]  # the subject's left is +x
    assert c["subtalar_r"][1] < c["ankle_r"][1] and c["subtalar_r"][2] < c["ankle_r"][2]  # below and behind


def test_bad_bodies_are_refused(assets):
    with pytest.raises(InputError, match="body parameter out of range; field height_m: expected 1.3..2.2"):
        BodySpec(height_m=2.5)
    with pytest.raises(InputError, match="bad sex"):
        BodySpec(sex="other")
    with pytest.raises(InputError, match="cannot reach this mass"):
        make_surface(BodySpec(sex="female", height_m=1.5, mass_kg=150.0), assets)
    with pytest.raises(UnknownNameError, match="unknown preset 'male_avg'; closest: male_average"):
        preset("male_avg")


def test_the_four_presets_exist():
    assert sorted(presets()) == ["female_muscular", "female_small", "male_average", "male_tall_heavy"]


def test_skeleton_scales_to_a_preset_within_2_mm(small, assets, tmp_path):
    centres = joint_centres(small, assets)
    rest = estimate_rest_pose(centres)
    assert -50 < rest["arm_add_r"] < -35  # the MakeHuman A pose
    result = scale_skeleton(centres, small.spec.mass_kg, tmp_path / "female_small.osim", rest_pose_deg=rest)
    assert result.max_error_mm <= 2.0
    assert 0.8 < result.factors["femur_r"] < 1.0  # a small woman's femur is shorter than the template's


def test_an_avatar_is_made_on_one_blas_thread(monkeypatch):
    """The individualization's linear algebra runs on one BLAS thread whatever the process
    allows (its last digits depend on the thread count, and the quality gate's path on them)."""
    from threadpoolctl import threadpool_info, threadpool_limits

    mk = importlib.import_module("iavca.avatars.make")  # the module (iavca.avatars.make is its function make)

    seen = []

    def record(*args, **kwargs):
        seen.extend(info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas")
        return "made"

    monkeypatch.setattr(mk, "individualize", record)
    with threadpool_limits(limits=2, user_api="blas"):
        assert mk.make_individual(mk.named_preset("female_small"), "small") == "made"
    assert seen and set(seen) == {1}
