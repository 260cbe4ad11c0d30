"""The end-to-end pipeline on a small embedded avatar: outputs, quality records, XDMF."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from lxml import etree

from iavca.avatars.store import load
from iavca.cli import main
from iavca.io import read_model
from iavca.io.xdmf_series import write_series
from iavca.skeleton.poses import named_poses


def test_repose_writes_every_output(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "repose",
            "preset:female_small",
            "--resolution",
            "small",
            "--pose",
            "standing",
            "--motion",
            str(named_poses()["walking"]),
            "--end",
            "0.15",
            "--stride",
            "5",
            "--no-png",
            "-o",
            str(out),
        ]
    )
    assert rc == 0  # frames with inverted elements are reported; only --strict fails the run
    for name in (
        "skeleton.osim",
        "standing.vtu",
        "standing.mot",
        "walking.xdmf",
        "walking.h5",
        "walking.mot",
        "quality.json",
    ):
        assert (out / name).is_file(), name
    records = json.loads((out / "quality.json").read_text())["records"]
    assert [r["pose"] for r in records] == ["walking"] * 2 + ["standing"]
    assert all(r["bone_rigidity_error_mm"] < 1e-6 for r in records)
    # the body overlapping itself is counted on every frame; the skin contact ran for every
    # frame (by default); the motion's first frame was finished, the next carried or finished
    assert all(isinstance(r[k], int) for r in records for k in ("skin_nodes_inside_body", "skin_faces_crossing"))
    assert all(r["skin_contact"] and "skin" in r["step_seconds"] and not r["fast"] for r in records)
    assert records[0]["finishing"] == "full" and records[1]["finishing"] in ("carried", "full")
    assert records[2]["finishing"] == "full"
    standing = records[-1]  # a pose gets the finishing pass: its volume restoration is reported per region
    assert all(set(z) == {"name", "before_mm3", "after_mm3", "offset_mm", "held"} for z in standing["volume_regions"])
    assert standing["volume_bulge_mm"] == max(
        (z["offset_mm"] for z in standing["volume_regions"]), key=abs, default=0.0
    )
    posed = read_model(out / "standing.vtu")
    assert posed.n_nodes == load("small").nodes_mm.shape[0]
    table = capsys.readouterr().out
    assert "standing" in table and "walking[1]" in table and "skin in body" in table
    # the motion reads back: quality one row per frame, one frame converted to a deck, every frame to files
    assert main(["quality", str(out / "walking.xdmf")]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert "2 frames" in rows[0] and rows[1].split()[:2] == ["frame", "time"] and len(rows) == 4
    assert main(["quality", str(out / "walking.xdmf"), "--frame", "1", "--json"]) == 0
    (record,) = json.loads(capsys.readouterr().out)["frames"]
    assert record["frame"] == 1 and record["n_inverted"] == 0 and record["n_elements"] == posed.n_elements
    assert main(["convert", str(out / "walking.xdmf"), "--frame", "1", str(tmp_path / "f1.k")]) == 0
    frame = read_model(tmp_path / "f1.k")
    assert frame.n_nodes == posed.n_nodes and frame.label_name(1) == "Skin" and frame.parts[1].mid > 0
    assert main(["convert", str(out / "walking.xdmf"), str(tmp_path / "frames" / "f.vtu")]) == 0
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == ["f_0000.vtu", "f_0001.vtu"]
    assert main(["convert", str(out / "walking.xdmf"), "--frame", "5", str(tmp_path / "f5.k")]) == 1  # no frame 5


def test_xdmf_series_shares_topology_and_reads_back(tmp_path):
    tets = np.array([[0, 1, 2, 3]])
    frames = [np.eye(4, 3) + k for k in range(3)]
    write_series(tmp_path / "m.xdmf", tets, np.array([7]), [0.0, 0.1, 0.2], iter(frames))
    with h5py.File(tmp_path / "m.h5") as h5:  # an independent reader: h5py + lxml
        assert h5["topology"].shape == (1, 4) and h5["geometry/2"].dtype == np.float32
        assert np.allclose(h5["geometry/2"][:], frames[2])
    doc = etree.parse(str(tmp_path / "m.xdmf"))
    grids = doc.findall(".//Grid[@GridType='Uniform']")
    assert [g.find("Time").get("Value") for g in grids] == ["0", "0.1", "0.2"]
    assert grids[1].find("Topology").get("Reference") == "XML"
    import meshio  # a second independent reader: meshio's XDMF time-series reader

    with meshio.xdmf.TimeSeriesReader(str(tmp_path / "m.xdmf")) as reader:
        points, cells = reader.read_points_cells()
        steps = [reader.read_data(k) for k in range(reader.num_steps)]
    assert cells[0].type == "tetra" and np.array_equal(cells[0].data, tets) and np.allclose(points, frames[0])
    assert [t for t, _, _ in steps] == [0.0, 0.1, 0.2] and all(
        np.array_equal(cd["label"][0], [7]) for _, _, cd in steps
    )


def test_quality_gate_untangles_walking_and_moves_skin_only_a_little(tmp_path):
    """male_average (small) walking with the default deformer: the deformer leaves inverted
    elements, the gate none; bones stay exactly where the deformer put them, and freed skin
    nodes move at most about one edge length."""
    from iavca.avatars.make import make
    from iavca.mesh.smoothing import mean_edge_lengths
    from iavca.repositioning.pipeline import pose_frames, prepare

    model = make(preset="male_average", resolution="small")
    rep = prepare(model, tmp_path)
    _, frames = pose_frames(rep.skeleton, "walking")
    values = frames[0].values
    deformed = rep.deformer.deform(rep.mapper.map(rep.skeleton.forward_kinematics(values)).transforms)
    result = rep.pose(values, "walking", skin_contact=False)  # the repair alone
    assert result.inverted_before_repair > 0 and result.quality.n_inverted == 0
    bone = rep.parts.segmentation.node_is_bone
    assert np.array_equal(result.nodes_mm[bone], deformed[bone])
    skin = model.boundary_nodes
    moved = np.linalg.norm(result.nodes_mm[skin] - deformed[skin], axis=1)
    assert 0.0 < result.skin_repair_mm == moved.max()
    assert np.count_nonzero(moved) < 0.02 * skin.size  # only around the folds
    # every node within its bound (mean rest edge lengths) of where the deformer put it
    from iavca.repositioning.settings import GateSettings

    settings = GateSettings()
    MAX_REPAIR_MOVE_EDGES, MAX_SKIN_MOVE_EDGES = settings.max_repair_move_edges, settings.max_skin_move_edges
    SKIN_PASSES, WIDER_PASSES = settings.skin_passes, settings.wider_passes

    edges = mean_edge_lengths(model)
    assert np.array_equal(rep.gate.edges_mm_, edges)
    move = np.linalg.norm(result.nodes_mm - deformed, axis=1)
    passes = (*SKIN_PASSES, *WIDER_PASSES)
    assert np.all(move[skin] <= max(MAX_SKIN_MOVE_EDGES, *(p[3] for p in passes)) * edges[skin] + 1e-9)
    assert np.all(
        move
        <= max(MAX_SKIN_MOVE_EDGES, MAX_REPAIR_MOVE_EDGES, *(p[1] for p in passes), *(p[3] for p in passes)) * edges
        + 1e-9
    )
    moved_nodes, offsets = result.repair_moves
    # the repair's moves (a motion's next frame starts from them), then the needle relocation's,
    # each within its bound of where the repair left it
    relocated = np.setdiff1d(np.flatnonzero(move > 0), moved_nodes)
    assert np.all(np.isin(moved_nodes, np.flatnonzero(move > 0)))
    repaired = deformed.copy()
    repaired[moved_nodes] += offsets
    assert np.all(np.linalg.norm(result.nodes_mm - repaired, axis=1) <= settings.needle_move_mm + 1e-9)
    assert np.allclose(repaired[relocated], deformed[relocated])  # untouched by the repair
    # the same frame again, started from this repair (as a motion's next frame is): nothing left to do
    again = rep.pose(values, "walking", warm_start=result, skin_contact=False)
    assert again.inverted_before_repair == result.inverted_before_repair and again.quality.n_inverted == 0
    np.testing.assert_array_equal(again.nodes_mm, result.nodes_mm)
    # a motion on two worker processes: frames in order, worker w taking frames w, w + 2, ...
    # each warm-started from its own previous frame
    names = ["a", "b", "c"]
    two = list(rep.poses([values] * 3, names, workers=2, skin_contact=False))
    assert [f.name for f in two] == names
    np.testing.assert_array_equal(two[0].nodes_mm, result.nodes_mm)  # both workers start cold
    np.testing.assert_array_equal(two[1].nodes_mm, result.nodes_mm)
    np.testing.assert_array_equal(two[2].nodes_mm, again.nodes_mm)  # worker 0's second frame, warm from its first


def test_repose_refuses_a_bad_worker_count(tmp_path, capsys):
    assert (
        main(
            [
                "repose",
                "preset:female_small",
                "--resolution",
                "small",
                "--motion",
                str(named_poses()["walking"]),
                "--workers",
                "0",
                "-o",
                str(tmp_path / "out"),
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert err.startswith("iavca: error: bad worker count") and "--workers" in err and err.count("\n") == 1


def test_motion_frames_resample_at_a_rate():
    from iavca.repositioning.pipeline import motion_frames
    from iavca.skeleton.model import Skeleton, template_path
    from iavca.skeleton.motion import read_motion

    walking = named_poses()["walking"]
    span = float(read_motion(walking).times_s[-1])
    times, frames = motion_frames(Skeleton(template_path()), walking, rate_hz=99 / span * (1 + 1e-9))
    assert len(times) == len(frames) == 100
    assert times[0] == 0.0 and abs(times[-1] - span) < 1e-6
    import pytest

    from iavca.errors import InputError

    with pytest.raises(InputError, match="walking.mot: bad resampling rate; field rate: expected > 0 Hz"):
        motion_frames(Skeleton(template_path()), walking, rate_hz=0.0)


def test_a_pose_ends_with_a_bounded_smoothing_pass(tmp_path):
    """female_small (small) sitting: the finishing pass after the repair (volume restored,
    then smoothing) leaves fewer elements below scaled Jacobian 0.2, none inverted, bones where
    they were, and soft tissue nearer its rest volume; the smoothing moves every node within
    its bound (skin a quarter edge, sliding along the skin)."""
    from iavca.avatars.make import make
    from iavca.repositioning.pipeline import pose_frames, prepare
    from iavca.repositioning.repair import improve_frame
    from iavca.repositioning.settings import GateSettings

    IMPROVE_EDGES, IMPROVE_SKIN_EDGES = GateSettings().improve_edges, GateSettings().improve_skin_edges

    model = make(preset="female_small", resolution="small")
    rep = prepare(model, tmp_path)
    _, frames = pose_frames(rep.skeleton, "sitting")
    plain = rep.pose(frames[0].values, "sitting", skin_contact=False)
    finished = rep.pose(frames[0].values, "sitting", improve=True, skin_contact=False)
    assert plain.smoothed_nodes == 0 < finished.smoothed_nodes and plain.volume_zones == () and finished.volume_zones
    # the steps' seconds: the finishing pass's only where it ran, and they add up to the pose's
    assert set(plain.step_seconds) == {"deform", "repair", "needles", "assess"}
    assert set(finished.step_seconds) == {*plain.step_seconds, "relax", "optimize", "volume", "smooth"}
    for result in (plain, finished):
        assert min(result.step_seconds.values()) >= 0.0
        assert sum(result.step_seconds.values()) == pytest.approx(result.seconds, rel=0.05, abs=0.05)
    assert finished.quality.share_sj_below_threshold < plain.quality.share_sj_below_threshold - 0.003
    assert abs(finished.quality.soft_volume_change) < abs(plain.quality.soft_volume_change)
    assert finished.quality.n_inverted == 0 and finished.quality.soft_nodes_inside_bone == 0
    from iavca.mesh.overlap import skin_inside_body

    for result in (plain, finished):
        assert result.quality.skin_nodes_inside_body == skin_inside_body(model, result.nodes_mm).size
    where = (
        finished.quality.skin_inside_body_where
    )  # per transition region or segment, most first (measured: 116, Hip_R 38, Hip_L 28, ...)
    assert sum(where.values()) == finished.quality.skin_nodes_inside_body and list(where.values()) == sorted(
        where.values(), reverse=True
    )
    assert set(where) <= {r.name for r in rep.parts.segmentation.regions} | set(rep.parts.segmentation.segments)
    bone = rep.parts.segmentation.node_is_bone
    np.testing.assert_array_equal(finished.nodes_mm[bone], plain.nodes_mm[bone])
    smoothed = improve_frame(model.with_nodes(plain.nodes_mm), rep.parts, rep.gate.edges_mm_, rep.gate.interfaces_)
    move = np.linalg.norm(smoothed - plain.nodes_mm, axis=1)
    skin = np.zeros(model.n_nodes, bool)
    skin[model.boundary_nodes] = True
    assert np.all(move[skin] <= IMPROVE_SKIN_EDGES * rep.gate.edges_mm_[skin] + 1e-9) and np.all(
        move <= IMPROVE_EDGES * rep.gate.edges_mm_ + 1e-9
    )
    assert np.count_nonzero(move) > 0 and np.array_equal(smoothed[bone], plain.nodes_mm[bone])


def test_reposition_in_one_call(tmp_path):
    import pytest

    import iavca
    from iavca.avatars.make import make
    from iavca.errors import InputError

    model = make(preset="female_small", resolution="small")
    (sitting,) = iavca.reposition(model, "sitting")
    assert (
        sitting.name == "sitting" and sitting.nodes_mm.shape == model.nodes_mm.shape and sitting.quality.n_inverted == 0
    )
    assert sitting.smoothed_nodes > 0  # a pose is smoothed by default
    (bent,) = iavca.reposition(
        "preset:female_small",
        {"knee_angle_r": -60.0, "hip_flexion_r": 30.0},
        resolution="small",
        improve=False,
        workdir=tmp_path,
    )
    assert bent.name == "pose" and bent.smoothed_nodes == 0 and (tmp_path / "skeleton.osim").is_file()
    moved = np.linalg.norm(bent.nodes_mm - model.nodes_mm, axis=1)
    assert moved.max() > 50.0  # the right leg moved
    frames = iavca.reposition(model, motion=named_poses()["walking"], end_s=0.3, rate_hz=10.0, fast=True)
    assert [f.name for f in frames] == [f"walking[{k}]" for k in range(len(frames))] and len(frames) >= 2
    assert all(f.smoothed_nodes == 0 and f.quality.n_inverted == 0 and f.finishing == "none" for f in frames)
    with pytest.raises(InputError, match="say what to reposition to"):
        iavca.reposition(model)
    with pytest.raises(InputError, match="expected a pose or a motion, got 'both'"):
        iavca.reposition(model, "sitting", motion=named_poses()["walking"])


def test_frames_are_finished_unless_fast():
    from iavca.repositioning.pipeline import finishing_on

    assert finishing_on() and not finishing_on(fast=True)
    assert finishing_on(True, fast=True) and not finishing_on(False)


def test_a_warm_started_repair_that_leaves_inverted_elements_is_redone_from_the_deformed_frame(tmp_path, monkeypatch):
    """In a motion each repair starts from the previous frame's; where that leaves elements
    inverted the repair runs again from the deformer's positions and the better result is kept."""
    from iavca.avatars.make import make
    from iavca.repositioning import gate, pipeline

    rep = pipeline.prepare(make(preset="female_small", resolution="small"), tmp_path)
    _, frames = pipeline.pose_frames(rep.skeleton, "sitting")
    first = rep.pose(frames[0].values, "first")
    assert first.inverted_before_repair > 0 and first.quality.n_inverted == 0 and first.repair_moves[0].size
    real, starts = gate.repair_frame, []

    def warm_fails(posed, parts, rest_mm, edges_mm, *, start_mm=None, **kwargs):
        starts.append("deformed" if start_mm is None else "warm")
        nodes, after = real(posed, parts, rest_mm, edges_mm, start_mm=start_mm, **kwargs)
        if start_mm is not None:  # as if the warm start had led the repair astray
            after = after.copy()
            after[:3] = -1.0
        return nodes, after

    monkeypatch.setattr(gate, "repair_frame", warm_fails)
    again = rep.pose(frames[0].values, "again", warm_start=first)
    assert starts == ["warm", "deformed"] and again.quality.n_inverted == 0
    np.testing.assert_allclose(again.nodes_mm, first.nodes_mm)  # the cold repair is the first frame's own


def test_the_volume_restoration_can_be_left_out(tmp_path, capsys):
    """``--no-volume`` (``restore_volume=False``): the finishing pass only smooths."""
    import json

    import iavca
    from iavca.avatars.make import make

    model = make(preset="female_small", resolution="small")
    (smoothed,) = iavca.reposition(model, "sitting", restore_volume=False)
    (finished,) = iavca.reposition(model, "sitting")
    assert (
        smoothed.volume_zones == ()
        and smoothed.bulge_mm == 0.0
        and smoothed.smoothed_nodes > 0
        and smoothed.quality.n_inverted == 0
    )
    assert finished.volume_zones and abs(finished.quality.soft_volume_change) < abs(smoothed.quality.soft_volume_change)
    out = tmp_path / "out"
    assert (
        main(
            [
                "-q",
                "repose",
                "preset:female_small",
                "--resolution",
                "small",
                "--pose",
                "sitting",
                "--no-volume",
                "--no-png",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    (record,) = json.loads((out / "quality.json").read_text())["records"]
    assert record["volume_regions"] == [] and record["volume_bulge_mm"] == 0.0 and record["smoothed_nodes"] > 0


def test_an_optimization_that_inverts_an_element_is_left_out():
    """The optimization pass's guard: a result with an element inverted that was not gives way
    to the positions the pass started from; one without is kept as it is."""
    from conftest import make_model

    from iavca.mesh.quality import scaled_jacobians
    from iavca.repositioning.repair import without_new_inversions

    posed = make_model(5, jitter=0.1)
    interior = np.setdiff1d(np.arange(posed.n_nodes), posed.boundary_nodes)
    moved = posed.nodes_mm.copy()
    moved[interior[-1]] += [0.3, 0.0, 0.0]
    before = scaled_jacobians(posed.nodes_mm, posed.tets)
    assert without_new_inversions(posed, moved, scaled_jacobians(moved, posed.tets), before) is moved
    moved[interior[0]] += [25.0, 0.0, 0.0]  # through its neighbours
    after = scaled_jacobians(moved, posed.tets)
    assert after.min() <= 0 and before.min() > 0
    np.testing.assert_array_equal(without_new_inversions(posed, moved, after, before), posed.nodes_mm)


def test_a_pose_by_coordinate_values_and_the_coordinate_list(tmp_path, capsys):
    import json

    from iavca.cli import main
    from iavca.skeleton.model import Skeleton

    assert main(["skeleton", "coordinates", "--json"]) == 0
    listed = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert listed["knee_angle_r"]["unit"] == "deg" and listed["pelvis_ty"]["unit"] == "m"
    assert listed["knee_angle_r"]["min"] < -100 < listed["knee_angle_r"]["max"]
    assert len(listed) == len(Skeleton().coordinates)
    out = tmp_path / "out"
    argv = ["repose", "preset:female_small", "--resolution", "small", "--no-png", "--no-improve"]
    assert main([*argv, "--set", "hip_flexion_r=90", "--set", "knee_angle_r=-100", "-o", str(out)]) == 0
    from iavca.skeleton.motion import read_motion

    applied = read_motion(out / "set.mot")  # the values the pose was made with, in degrees
    assert applied.column("knee_angle_r")[0] == pytest.approx(-100.0)
    assert applied.column("hip_flexion_r")[0] == pytest.approx(90.0)
    assert applied.column("knee_angle_l")[0] == pytest.approx(0.0)  # the others at their defaults
    record = json.loads((out / "quality.json").read_text())["records"]
    assert [r["pose"] for r in record] == ["set"] and record[0]["n_inverted"] == 0
    # a malformed value or an unknown name: a clear error before any work, nothing written
    capsys.readouterr()
    assert main([*argv, "--set", "knee_angle_r", "-o", str(tmp_path / "bad")]) == 1
    assert "--set" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main([*argv, "--set", "knee_angel_r=-90", "-o", str(tmp_path / "bad")]) == 1
    assert "knee_angle_r" in capsys.readouterr().err  # the close-name suggestion


def test_the_scaled_skeleton_carries_the_avatars_bones_and_replays_the_motion(tmp_path, capfd):
    """skeleton.osim comes with Geometry/<body>.stl, the avatar's bone surfaces in each body's
    frame: OpenSim loads every one of them (no missing-geometry warning), the femur's surface
    reaches round the hip centre (the femur body's origin), and the applied .mot replays."""
    import pyvista as pv

    from iavca.skeleton.bindings import opensim as osim
    from iavca.skeleton.model import Skeleton, resolve_motion
    from iavca.skeleton.motion import read_motion

    out = tmp_path / "out"
    argv = ["repose", "preset:female_small", "--resolution", "small", "--no-png", "--no-improve"]
    assert main([*argv, "--motion", str(named_poses()["walking"]), "--stride", "9", "-o", str(out)]) == 0
    files = sorted(p.stem for p in (out / "Geometry").glob("*.stl"))
    assert {"pelvis", "femur_r", "tibia_l", "humerus_r", "thorax", "head"} <= set(files)
    capfd.readouterr()
    model = osim.Model(str(out / "skeleton.osim"))
    state = model.initSystem()
    decorations = osim.ArrayDecorativeGeometry()
    model.generateDecorations(True, model.getDisplayHints(), state, decorations)
    printed = capfd.readouterr()
    assert "couldn't" not in (printed.out + printed.err).lower()
    assert decorations.size() >= len(files)  # a mesh that fails to load adds no decoration
    for name in files:
        body = model.getBodySet().get(name)
        assert body.getPropertyByName("attached_geometry").size() == 1
    femur = np.asarray(pv.read(out / "Geometry" / "femur_r.stl").points)  # metres, femur_r's frame
    assert np.linalg.norm(femur, axis=1).min() < 0.03  # the head around the hip centre
    assert 0.25 < np.ptp(femur[:, 1]) < 0.5  # as long as a femur
    skeleton = Skeleton(out / "skeleton.osim")
    frames = resolve_motion(skeleton, read_motion(out / "walking.mot"))
    assert len(frames) >= 2 and all(
        np.isfinite(skeleton.forward_kinematics(f.values).translations_m).all() for f in frames
    )


def test_clamping_is_reported_per_coordinate_with_frames_and_largest_excess(tmp_path):
    import json

    from iavca.skeleton.model import Skeleton
    from iavca.skeleton.motion import write_motion

    info = Skeleton().info("hip_flexion_r")
    high_deg = info.from_si(info.range[1])
    values = np.array([[high_deg - 10.0], [high_deg + 5.0], [high_deg + 12.5]])  # two frames beyond
    motion = write_motion(tmp_path / "beyond.mot", [0.0, 0.1, 0.2], ["hip_flexion_r"], values, in_degrees=True)
    out = tmp_path / "out"
    argv = ["repose", "preset:female_small", "--resolution", "small", "--no-png", "--motion", str(motion)]
    assert main([*argv, "-o", str(out)]) == 0
    clamped = json.loads((out / "quality.json").read_text())["clamped"]
    assert clamped == {"beyond": {"hip_flexion_r": {"frames": 2, "largest_excess": pytest.approx(12.5)}}}
    assert main([*argv, "--strict-ranges", "-o", str(tmp_path / "strict")]) == 1  # refused instead
