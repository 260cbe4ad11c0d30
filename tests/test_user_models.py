"""A user's own OpenSim model drives the avatar (``--osim``): the six public model families in
tests/data/osim (unmodified, xz-compressed; README there), body maps, registration, fidelity."""

from __future__ import annotations

import json
import lzma
import tomllib
from pathlib import Path

import numpy as np
import opensim as osim
import pytest
from scipy.spatial.transform import Rotation

from iavca.avatars.make import make
from iavca.cli import main
from iavca.skeleton.bodymap import BodyMapError, detect_body_map, load_body_map
from iavca.skeleton.model import Skeleton
from iavca.skeleton.motion import write_motion
from iavca.skeleton.sweeps import composed_motion

DATA = Path(__file__).parent / "data" / "osim"
_TABLE = tomllib.loads((DATA / "families.toml").read_text())
#: model file -> the body map it must be detected as
FAMILIES = {name: row["body_map"] for name, row in _TABLE.items()}
#: model file -> the coordinate map its motions need on the template path (None: same names and signs)
COORDINATE_MAPS = {name: row["coordinate_map"] or None for name, row in _TABLE.items()}


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """The six models decompressed into a scratch folder."""
    where = tmp_path_factory.mktemp("osim")
    out = {}
    for name in FAMILIES:
        out[name] = where / f"{name}.osim"
        out[name].write_bytes(lzma.decompress((DATA / f"{name}.osim.xz").read_bytes()))
    return out


@pytest.fixture(scope="module")
def rep(tmp_path_factory):
    from iavca.repositioning.pipeline import prepare

    return prepare(make(preset="female_small", resolution="small"), tmp_path_factory.mktemp("fit"))


def _frames(skeleton: Skeleton, n: int) -> list[dict]:
    _, values = composed_motion(skeleton, n)
    return [skeleton.resolve({k: v[i] for k, v in values.items()}, degrees=False).values for i in range(n)]


@pytest.mark.parametrize("name", FAMILIES)
def test_each_family_is_detected_and_drives_the_avatar_within_half_a_degree(models, rep, name):
    user = Skeleton(models[name], check=False)
    assert detect_body_map(user.bodies).name == FAMILIES[name]
    driven = rep.driven_by(user)
    assert driven.user_model and driven.skeleton is user
    reg = driven.driver.registration
    assert 0.7 < reg.scale < 1.0  # the models are ~1.75-1.8 m, the avatar 1.52 m
    assert max(reg.axis_error_deg.values()) < 2.0  # the legs' axes differ by the models' geometry
    worst = 0.0
    for fr in driven.poses(_frames(user, 5), [f"f{k}" for k in range(5)], skin_contact=False):  # kinematics only
        assert fr.quality.n_inverted == 0
        worst = max(worst, fr.fidelity.worst_deg)
        # every body the avatar moves rigidly is compared
        assert {"pelvis", "femur_r", "tibia_l", "calcn_r"} <= set(fr.fidelity.body_deg)
    assert worst <= 1e-6  # the target is 0.5 deg; the bones follow exactly, to rounding


def test_bones_follow_opensim_itself(models, rep):
    """Independent of iavca's kinematics: each body's rotation relative to its parent from
    OpenSim's own API against the posed mesh's bone nodes fitted by SVD in this test."""
    path = models["LaiUhlrich2022"]
    driven = rep.driven_by(path)
    user = driven.skeleton
    values = _frames(user, 5)[2]  # mid-stride
    fr = driven.pose(values, "stride", skin_contact=False)
    m = osim.Model(str(path))
    state = m.initSystem()

    def relative(vals, child, parent):
        for c in m.getCoordinateSet():
            if not c.getLocked(state):
                c.setValue(state, vals[c.getName()], False)
        m.realizePosition(state)
        b = m.getBodySet()
        # A.findTransformBetween(B) is A's frame in B's; kept in a name: R() refers into it
        x = b.get(child).findTransformBetween(state, b.get(parent))
        rot = x.R()
        return np.array([[rot.get(i, j) for j in range(3)] for i in range(3)])  # child in parent

    seg = rep.parts.segmentation
    a = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # OpenSim ground -> avatar axes

    def bone_rotation(name):
        k = seg.segments.index(name)
        nodes = np.flatnonzero((seg.node_segment == k) & seg.node_is_bone)
        x = rep.model.nodes_mm[nodes] - rep.model.nodes_mm[nodes].mean(axis=0)
        y = fr.nodes_mm[nodes] - fr.nodes_mm[nodes].mean(axis=0)
        u, _, vt = np.linalg.svd(x.T @ y)
        return vt.T @ np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T

    ref = driven.rest_values
    for child, parent in (("femur_r", "pelvis"), ("tibia_r", "femur_r"), ("humerus_l", "torso")):
        # the child's change relative to the parent, in the parent's frame at the registered pose
        change = relative(values, child, parent) @ relative(ref, child, parent).T
        bp = bone_rotation(parent if parent != "torso" else "thorax")
        bc = bone_rotation(child)
        # in ground at the registered pose: parent's ground rotation there
        for c in m.getCoordinateSet():
            if not c.getLocked(state):
                c.setValue(state, ref[c.getName()], False)
        m.realizePosition(state)
        x = m.getBodySet().get(parent).getTransformInGround(state)
        r = x.R()
        p0 = np.array([[r.get(i, j) for j in range(3)] for i in range(3)])
        expected = a @ p0 @ change @ p0.T @ a.T
        angle = np.degrees(Rotation.from_matrix(expected.T @ bp.T @ bc).magnitude())
        assert angle < 1e-6, (child, angle)


def test_cli_repose_with_a_users_model(models, tmp_path, capsys):
    user = Skeleton(models["Rajagopal2016"], check=False)
    times, values = composed_motion(user, 4)
    names = list(values)
    write_motion(
        tmp_path / "m.mot", times, names, np.array([[user.info(n).from_si(v) for v in values[n]] for n in names]).T
    )
    out = tmp_path / "out"
    args = ["repose", "preset:female_small", "--resolution", "small", "--osim", str(models["Rajagopal2016"])]
    assert main([*args, "--motion", str(tmp_path / "m.mot"), "--fast", "-o", str(out)]) == 0
    records = json.loads((out / "quality.json").read_text())["records"]
    assert not any(r["skin_contact"] for r in records) and all(r["finishing"] == "none" and r["fast"] for r in records)
    printed = capsys.readouterr().out
    assert "follow deg" in printed
    q = json.loads((out / "quality.json").read_text())
    assert q["driver"]["kind"] == "user model" and q["driver"]["body_map"] == "rajagopal"
    assert sorted(q["driver"]["unmapped_bodies"]) == ["patella_l", "patella_r"]
    assert len(q["records"]) == 4 and max(r["fidelity_deg"] for r in q["records"]) <= 0.5
    assert q["clamped"] == {}  # the model's own ranges: nothing clamped
    # the named poses are the template's values: refused with a user's model
    assert main([*args, "--pose", "sitting", "-o", str(tmp_path / "out2")]) == 1
    assert "named poses" in capsys.readouterr().err


def _model_with(tmp_path: Path, extra: str) -> Path:
    """gait2392 with one more body, ``extra``, on the torso (no shipped map explains it)."""
    m = osim.Model(str(tmp_path / "src.osim"))
    body = osim.Body(extra, 1.0, osim.Vec3(0), osim.Inertia(0.01, 0.01, 0.01))
    torso = m.getBodySet().get("torso")
    joint = osim.WeldJoint(f"{extra}_weld", torso, osim.Vec3(0, 0.3, 0), osim.Vec3(0), body, osim.Vec3(0), osim.Vec3(0))
    m.addBody(body)
    m.addJoint(joint)
    m.finalizeConnections()
    out = tmp_path / f"with_{extra}.osim"
    m.printToXML(str(out))
    return out


def test_an_unknown_model_is_refused_naming_its_bodies(models, rep, tmp_path):
    (tmp_path / "src.osim").write_bytes(models["gait2392_thelen2003muscle"].read_bytes())
    path = _model_with(tmp_path, "jetpack")
    with pytest.raises(BodyMapError) as err:
        rep.driven_by(path)
    text = str(err.value)
    assert "jetpack" in text and "--map" in text and "gait2392" in text
    # a body map that lists it as unmapped makes it work
    src = load_body_map("gait2392").source.read_text()
    (tmp_path / "mine.toml").write_text(src + '\n[unmapped]\njetpack = "carried on the back"\n')
    driven = rep.driven_by(path, tmp_path / "mine.toml")
    assert driven.driver.body_map.unmapped == {"jetpack": "carried on the back"}


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace('femur_r = "femur_r"', 'femur_r = "femur_x"'), "does not have: femur_x"),
        (
            lambda t: t.replace('tibia_r = "tibia_r"', 'tibia_r = "calcn_r"') + '[unmapped]\ntibia_r = "x"\n',
            "whose parent is talus_r",
        ),
        (lambda t: t.replace('pelvis = "pelvis"', 'pelvis = "pelvis"\nwing_r = "torso"'), "segments the avatar"),
        (lambda t: t.replace("extension = [17, 16, 15, 14, 12, 12]", "extension = [1, 2]"), "malformed shares"),
        (lambda t: t.replace('["lumbar5", "lumbar4"', '["lumbar4", "lumbar5"'), "parent segment is pelvis"),
        (lambda t: t + "\nwhatever = 1\n", "unknown key"),
    ],
)
def test_bad_body_maps(models, rep, tmp_path, edit, message):
    path = tmp_path / "map.toml"
    path.write_text(edit(load_body_map("hamner").source.read_text()))
    with pytest.raises(BodyMapError, match=message) as err:
        rep.driven_by(models["FullBodyModel_Hamner2010_v2_0"], path)
    assert str(path) in str(err.value)


def _template_name_and_scale(cmap, name: str) -> tuple[str, float]:
    if cmap is None:
        return name, 1.0
    target = cmap.rename.get(name, name)
    return target, cmap.scale.get(target, 1.0)


@pytest.mark.parametrize("name", FAMILIES)
def test_template_ranges_hold_every_familys_ranges(models, name):
    """No motion inside its own model's range is clamped on the template path (ranges wider
    than +-180 deg, LaiUhlrich 2022's "unbounded" +-10 and +-100 rad, count as +-180)."""
    from iavca.skeleton.model import RANGE_ROUNDING
    from iavca.skeleton.motion import load_map

    template = Skeleton()
    user = Skeleton(models[name], check=False)
    cmap = load_map(COORDINATE_MAPS[name]) if COORDINATE_MAPS[name] else None
    checked = 0
    for cname, info in user.coordinates.items():
        if info.dependent or (cmap is not None and cname in cmap.drop):
            continue
        target, scale = _template_name_and_scale(cmap, cname)
        assert target in template.coordinates, cname
        low, high = sorted(scale * v for v in info.range)
        if info.rotational:
            low, high = max(low, -np.pi), min(high, np.pi)
        t_low, t_high = template.coordinates[target].range
        assert t_low - RANGE_ROUNDING <= low and high <= t_high + RANGE_ROUNDING, (cname, info.range, (t_low, t_high))
        checked += 1
    assert checked >= 20


@pytest.mark.parametrize("name", FAMILIES)
def test_coordinate_maps_signs_agree_with_the_source_model(models, name):
    """Each coordinate at 60 % of its range, alone: every body's rotation relative to its parent
    (in the parent's frame) turns the same in the template, through the map, as in the source
    model, except the coupled knees and the lumbar bending and rotation spread over five levels."""
    from iavca.skeleton.motion import load_map

    template = Skeleton()
    user = Skeleton(models[name], check=False)
    cmap = load_map(COORDINATE_MAPS[name]) if COORDINATE_MAPS[name] else None
    bodies = [(b, user.joint_parent[j]) for j, b in user.joint_child.items() if b in template.bodies]
    bodies = [(b, p) for b, p in bodies if p in template.bodies or p == "ground"]

    def relative(poses, child, parent):
        r = {n: poses.rotations[k] for k, n in enumerate(poses.bodies)}
        return (np.eye(3) if parent == "ground" else r[parent]).T @ r[child]

    base_u = user.forward_kinematics(user.resolve({}, warn=False).values)
    base_t = template.forward_kinematics(template.resolve({}, warn=False).values)
    for cname, info in user.coordinates.items():
        if not info.rotational or info.dependent or info.locked or cname.startswith(("knee_angle", "lumbar", "L5_S1")):
            continue
        value = info.default + 0.6 * (min(info.range[1], np.pi) - info.default)
        target, scale = _template_name_and_scale(cmap, cname)
        t_default = template.coordinates[target].default
        pu = user.forward_kinematics(user.resolve({cname: value}, degrees=False, warn=False).values)
        change = scale * (value - info.default)
        pt = template.forward_kinematics(template.resolve({target: t_default + change}, degrees=False).values)
        for child, parent in bodies:
            if parent not in ("ground", *template.bodies) or (child, parent) == ("torso", "pelvis"):
                continue
            cu = relative(pu, child, parent) @ relative(base_u, child, parent).T
            ct = relative(pt, child, parent) @ relative(base_t, child, parent).T
            angle = np.degrees(Rotation.from_matrix(cu.T @ ct).magnitude())
            assert angle < 1e-3, (cname, child, parent, angle)
