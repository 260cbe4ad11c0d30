"""The OpenSim template, posing, motion files, scaling and pose mapping (real OpenSim 4.6)."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
import opensim as osim
import pytest

from iavca.avatars.load import joint_centres_from_file
from iavca.errors import InputError, UnknownNameError
from iavca.skeleton.build import write_template
from iavca.skeleton.model import PoseError, Skeleton, resolve_motion, template_path
from iavca.skeleton.motion import apply_map, load_map, read_motion, write_motion
from iavca.skeleton.posemap import FrameMap, PoseMapper, joint_centres_mm
from iavca.skeleton.poses import named_poses
from iavca.skeleton.scale import load_joint_map, scale_skeleton

ROOT = Path(__file__).resolve().parents[1]
NAMED = (
    "standing",
    "walking",
    "running",
    "sitting",
    "squatting",
    "deep_squat",
    "cross_legged",
    "arm_raise",
    "reaching_overhead",
    "arms_crossed",
)


@pytest.fixture(scope="module")
def skeleton() -> Skeleton:
    return Skeleton()


def test_template_loads_in_opensim():
    model = osim.Model(str(template_path()))
    model.initSystem()
    assert (
        model.getNumBodies(),
        model.getNumJoints(),
        model.getNumCoordinates(),
        model.getConstraintSet().getSize(),
    ) == (27, 27, 58, 12)


NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def test_committed_template_is_the_build_script_output(tmp_path):
    """The same text, numbers equal to 1e-12 mm/rad (numpy releases differ in the last digit
    of a normalized axis)."""
    out = write_template(ROOT / "skeletons" / "template.toml", tmp_path / "t.osim")
    built, committed = (Path(p).read_text() for p in (out, template_path()))
    stale = "skeletons/iavca_template.osim is stale: run skeletons/build_template.py"
    assert NUMBER.split(built) == NUMBER.split(committed), stale
    a, b = (np.array([float(x) for x in NUMBER.findall(t)]) for t in (built, committed))
    assert a.shape == b.shape and np.allclose(a, b, rtol=1e-12, atol=1e-12), stale


def test_coordinate_names_follow_opensim_full_body_models(skeleton):
    names = set(skeleton.coordinates)
    for side in "rl":
        for base in (
            "hip_flexion",
            "hip_adduction",
            "hip_rotation",
            "knee_angle",
            "ankle_angle",
            "subtalar_angle",
            "mtp_angle",
            "arm_flex",
            "arm_add",
            "arm_rot",
            "elbow_flex",
            "pro_sup",
            "wrist_flex",
            "wrist_dev",
        ):
            assert f"{base}_{side}" in names
    for n in (
        "pelvis_tilt",
        "pelvis_list",
        "pelvis_rotation",
        "pelvis_tx",
        "pelvis_ty",
        "pelvis_tz",
        "lumbar_extension",
        "lumbar_bending",
        "lumbar_rotation",
        "t12_l1_extension",
        "neck_extension",
        "head_extension",
    ):
        assert n in names
    assert set(skeleton.bodies) >= {
        "pelvis",
        "femur_r",
        "tibia_l",
        "talus_r",
        "calcn_l",
        "toes_r",
        "lumbar5",
        "lumbar1",
        "thorax",
        "neck",
        "head",
        "humerus_r",
        "ulna_l",
        "radius_r",
        "hand_l",
    }


def test_resolve_clamps_and_warns_or_raises(skeleton, caplog):
    with caplog.at_level(logging.WARNING):
        r = skeleton.resolve({"knee_angle_r": -170.0, "hip_flexion_l": 45.0})
    assert [(c.name, c.requested, round(c.applied, 9)) for c in r.clamped] == [("knee_angle_r", -170.0, -155.0)]
    assert r.values["knee_angle_r"] == pytest.approx(np.radians(-155))
    assert r.values["hip_flexion_l"] == pytest.approx(np.radians(45))
    assert "knee_angle_r -170 -> -155" in caplog.text
    with pytest.raises(PoseError, match=r"knee_angle_r = -170 is outside its range \[-155, 10\]"):
        skeleton.resolve({"knee_angle_r": -170.0}, strict=True)
    with pytest.raises(
        UnknownNameError, match="unknown coordinate of iavca_template 'hip_flex_r'; closest: hip_flexion_r"
    ):
        skeleton.resolve({"hip_flex_r": 10})
    with pytest.raises(PoseError, match="must be finite"):
        skeleton.resolve({"hip_flexion_r": float("nan")})


def test_dependent_coordinates_come_from_the_couplers(skeleton):
    r = skeleton.resolve({"lumbar_extension": -37.0, "L3_L4_FE": 80.0})
    assert r.ignored == ("L3_L4_FE",)
    assert r.values["L3_L4_FE"] == pytest.approx(np.radians(-37.0) * 15 / 74, rel=1e-5)  # shares kept to 6 decimals
    assert r.values["L1_L2_LB"] == 0.0
    # the lumbar levels together turn by the whole lumbar_extension
    fk = skeleton.forward_kinematics(r.values)
    rel = fk.body("lumbar1")[0] @ np.linalg.inv(fk.body("pelvis")[0])
    angle = np.degrees(np.arctan2(rel[1, 0], rel[0, 0]))
    assert angle == pytest.approx(-37.0, abs=1e-9)


def test_locked_coordinates_are_kept(tmp_path, caplog):
    model = osim.Model(str(template_path()))
    model.updCoordinateSet().get("mtp_angle_r").setDefaultLocked(True)
    model.initSystem()
    model.printToXML(str(tmp_path / "locked.osim"))
    sk = Skeleton(tmp_path / "locked.osim")
    with caplog.at_level(logging.WARNING):
        r = sk.resolve({"mtp_angle_r": 20.0})
    assert r.ignored == ("mtp_angle_r",) and r.values["mtp_angle_r"] == 0.0
    with pytest.raises(PoseError, match="mtp_angle_r is locked at 0"):
        sk.resolve({"mtp_angle_r": 20.0}, strict=True)
    sk.forward_kinematics(r.values)  # does not try to set the locked coordinate


def test_unloadable_model(tmp_path):
    (tmp_path / "bad.osim").write_text("<OpenSimDocument><Model><BodySet><objects><Body name='x'><mass>oops")
    with pytest.raises(InputError, match="bad.osim:1: not well-formed XML"):
        Skeleton(tmp_path / "bad.osim")
    with pytest.raises(InputError, match="no such OpenSim model file"):
        Skeleton(tmp_path / "none.osim")


@pytest.mark.parametrize("name", NAMED)
def test_named_poses_apply_without_clamping(skeleton, name):
    motion = read_motion(named_poses()[name])
    frames = resolve_motion(skeleton, motion)
    assert all(not f.clamped and not f.ignored for f in frames)
    assert motion.in_degrees and set(motion.columns) == set(skeleton.independent_coordinates)


def test_named_pose_angles(skeleton):
    squat = read_motion(named_poses()["squatting"])
    assert -squat.column("knee_angle_r")[0] >= 110 and squat.column("hip_flexion_r")[0] >= 100
    sit = read_motion(named_poses()["sitting"])
    assert sit.column("hip_flexion_l")[0] == 90 and sit.column("knee_angle_l")[0] == -90
    walk = read_motion(named_poses()["walking"])
    knee = -walk.column("knee_angle_r")
    assert 55 <= knee.max() <= 65 and walk.times_s[-1] < 1.1
    assert np.allclose(
        walk.column("hip_flexion_l"), np.roll(walk.column("hip_flexion_r"), -walk.n_frames // 2 - 1), atol=8
    )


def test_deep_and_overhead_pose_angles(skeleton):
    """The deep squat reaches knee >= 130 and ankle dorsiflexion >= 40 deg, the arm raise
    shoulder flexion 165 deg (both at their middle frame, the named pose), each frame with the
    lowest foot point at the standing height (grounded), and both return to standing."""
    feet = ("calcn_r", "calcn_l", "toes_r", "toes_l")

    def lowest_m(values):
        poses = skeleton.forward_kinematics(values)
        return min(poses.body(b)[1][1] for b in feet)

    ground = lowest_m(skeleton.resolve({}).values)
    for name, column, peak in (("deep_squat", "knee_angle_r", -140), ("arm_raise", "arm_flex_l", 165)):
        motion = read_motion(named_poses()[name])
        middle = motion.n_frames // 2
        assert motion.column(column)[middle] == pytest.approx(peak, abs=0.5)
        assert motion.column(column)[0] == pytest.approx(0.0, abs=0.5)
        frames = resolve_motion(skeleton, motion)
        for k in (0, middle // 2, middle):
            assert lowest_m(frames[k].values) == pytest.approx(ground, abs=1e-6)
    squat = read_motion(named_poses()["deep_squat"])
    assert -squat.column("knee_angle_l").min() >= 130 and squat.column("ankle_angle_r").max() >= 40


def _write_mot(path: Path, body: str) -> Path:
    path.write_text(body)
    return path


def test_motion_file_errors(tmp_path):
    head = "walk\nversion=1\nnRows=3\nnColumns=2\ninDegrees=yes\nendheader\ntime\tknee_angle_r\n"
    with pytest.raises(InputError, match="missing 'endheader' line"):
        read_motion(_write_mot(tmp_path / "a.mot", "walk\nnRows=1\nnColumns=2\ntime\tknee_angle_r\n0\t1\n"))
    with pytest.raises(
        InputError, match=r"NaN or infinite values; first in row 2 \(time 0.1 s\); field column 'knee_angle_r'"
    ):
        read_motion(_write_mot(tmp_path / "b.mot", head + "0\t1\n0.1\tnan\n0.2\t3\n"))
    with pytest.raises(InputError, match="time does not increase at row 3"):
        read_motion(_write_mot(tmp_path / "c.mot", head + "0\t1\n0.2\t2\n0.1\t3\n"))
    with pytest.raises(InputError, match="no rows"):
        read_motion(_write_mot(tmp_path / "d.mot", head.replace("nRows=3", "nRows=0")))
    with pytest.raises(InputError, match="no such motion file"):
        read_motion(tmp_path / "missing.mot")


def test_motion_for_another_model_needs_a_map(tmp_path, skeleton):
    cols = [
        "pelvis_tx",
        "knee_angle_r",
        "knee_angle_r_beta",
        "hip_flexion_r",
        "r_shoulder_elev",
        "elbow_flexion",
        "wrist_dev_rr",
    ]
    times = [0.0, 0.1]
    path = write_motion(tmp_path / "other.mot", times, cols, np.zeros((2, len(cols))))
    with pytest.raises(
        InputError, match="motion for another model: 4 of 7 columns are not coordinates of iavca_template"
    ):
        resolve_motion(skeleton, read_motion(path))


def test_rajagopal_map_flips_knee_and_drops_beta(tmp_path, skeleton):
    cols = ["knee_angle_r", "knee_angle_r_beta", "hip_flexion_r", "knee_angle_l", "knee_angle_l_beta"]
    path = write_motion(
        tmp_path / "opencap.mot",
        [0.0, 0.5],
        cols,
        np.array([[100.0, 100.0, 20.0, 5.0, 5.0], [30.0, 30.0, 10.0, 0.0, 0.0]]),
    )
    mapped = apply_map(read_motion(path), load_map("rajagopal"))
    assert mapped.columns == ("knee_angle_r", "hip_flexion_r", "knee_angle_l")
    assert mapped.column("knee_angle_r").tolist() == [-100.0, -30.0]
    frames = resolve_motion(skeleton, mapped)
    assert not frames[0].clamped
    with pytest.raises(UnknownNameError, match="unknown coordinate map 'rajagopol'; closest: rajagopal"):
        load_map("rajagopol")


def test_map_file_errors(tmp_path):
    (tmp_path / "m.toml").write_text("[coordinates.knee_angle_r]\nscle = -1\n")
    with pytest.raises(InputError, match="unknown key in coordinate map; field coordinates.knee_angle_r.scle"):
        load_map(tmp_path / "m.toml")
    (tmp_path / "n.toml").write_text("[rename\n")
    with pytest.raises(InputError, match="malformed TOML"):
        load_map(tmp_path / "n.toml")


def test_motion_window_stride_resample():
    motion = read_motion(named_poses()["walking"])
    w = motion.window(start_s=0.2, end_s=0.6)
    assert w.times_s[0] >= 0.2 and w.times_s[-1] <= 0.6
    assert motion.window(stride=3).n_frames == len(range(0, motion.n_frames, 3))
    r = motion.window(rate_hz=100.0)
    assert np.allclose(np.diff(r.times_s), 0.01)
    assert np.interp(0.5, motion.times_s, motion.column("knee_angle_r")) == pytest.approx(
        np.interp(0.5, r.times_s, r.column("knee_angle_r")), abs=0.5
    )
    with pytest.raises(InputError, match="time window outside the motion"):
        motion.window(start_s=5.0)
    with pytest.raises(InputError, match="bad frame stride"):
        motion.window(stride=0)


def _template_centres(skeleton: Skeleton) -> dict[str, np.ndarray]:
    poses = skeleton.forward_kinematics(skeleton.resolve({}).values)
    return joint_centres_mm(poses)


def test_scaling_puts_every_joint_centre_within_2_mm(tmp_path, skeleton):
    jm = load_joint_map()
    centres = _template_centres(skeleton)
    rng = np.random.default_rng(7)
    avatar = {
        a: centres[j] * np.array([0.97, 1.08, 1.03]) + np.array([10.0, -25.0, 4.0]) + rng.normal(0, 4, 3)
        for j, a in jm["joints"].items()
    }
    result = scale_skeleton(avatar, 68.0, tmp_path / "scaled.osim")
    assert result.max_error_mm <= 2.0
    assert result.factors["femur_r"] == pytest.approx(1.08, abs=0.03)
    scaled = Skeleton(result.path)  # written, and OpenSim loads it
    assert sum(scaled.model.getBodySet().get(i).getMass() for i in range(scaled.model.getNumBodies())) == pytest.approx(
        68.0
    )
    again = _template_centres(scaled)
    assert max(np.linalg.norm(again[j] - avatar[a]) for j, a in jm["joints"].items()) <= 2.0
    with pytest.raises(InputError, match="lacks 1 joint centres the joint map needs: wrist_l"):
        scale_skeleton({k: v for k, v in avatar.items() if k != "wrist_l"}, 68.0, tmp_path / "x.osim")
    with pytest.raises(InputError, match="bad body mass"):
        scale_skeleton(avatar, 0.0, tmp_path / "x.osim")


def test_joint_centres_from_node_sets(tmp_path):
    from conftest import make_model

    import iavca
    from iavca import NodeSet

    m = make_model(2)
    m = iavca.FEModel.from_arrays(
        m.nodes_mm, m.tets, m.labels, node_sets=(NodeSet(1, "joint_centre:knee_r", np.array([0, 1])),)
    )
    iavca.write_model(m, tmp_path / "a.k")
    centres = joint_centres_from_file(tmp_path / "a.k")
    assert np.allclose(centres["knee_r"], m.nodes_mm[[0, 1]].mean(axis=0))
    (tmp_path / "j.toml").write_text("knee_r = [1, 2]\n")
    with pytest.raises(InputError, match="bad joint centre; field knee_r"):
        joint_centres_from_file(tmp_path / "j.toml")


def test_pose_mapping_round_trip(skeleton):
    _, rest = skeleton.pose({})
    mapper = PoseMapper(rest, skeleton.joint_child)
    motion = read_motion(named_poses()["running"])
    worst = 0.0
    for frame in resolve_motion(skeleton, motion)[::5]:
        posed = skeleton.forward_kinematics(frame.values)
        m = mapper.map(posed)
        rebuilt = mapper.rebuild(m.proximal_mm, m.distal_mm, m.twist_rad)
        worst = max(
            worst,
            np.abs(rebuilt.rotations - m.transforms.rotations).max(),
            np.abs(rebuilt.translations_mm - m.transforms.translations_mm).max() / 1000.0,
        )
        # each segment's transform carries its joint centre from rest to posed (avatar frame, mm)
        rest_c, posed_c = joint_centres_mm(rest), joint_centres_mm(posed)
        for j in ("hip_r", "ankle_l", "elbow_r", "C0_C1"):
            child = skeleton.joint_child[j]
            assert np.allclose(m.transforms[child].apply(rest_c[j][None])[0], posed_c[j], atol=1e-9)
    assert worst <= 1e-9


def test_frame_map_axes():
    f = FrameMap.default()
    assert np.allclose(
        f.points(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])), [[0, 0, 1000], [0, 1000, 0], [-1000, 0, 0]]
    )
    assert np.linalg.det(f.rotation) == pytest.approx(1.0)
