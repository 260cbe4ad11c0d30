"""Population batches on dask.distributed: a small plan, resume, a failing case, and a worker
killed mid-run."""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from iavca.batch.run import EXAMPLE_PLAN, read_plan, run_batch
from iavca.errors import InputError

PLAN = """
resolution = "small"
deformers = ["lbs"]
poses = ["sitting", "standing"]
[outputs]
vtu = true
png = true
[[avatars]]
preset = "female_small"
[[avatars]]
preset = "male_average"
"""


@pytest.fixture(scope="module")
def cluster():
    from iavca.batch.run import start_client

    client, cluster = start_client(2, None)
    yield client, cluster
    client.close()
    cluster.close()


def _cases(out):
    return sorted(p.name for p in (out / "cases").iterdir())


def test_a_motion_case_streams_its_frames_into_one_series(tmp_path, cluster):
    import h5py

    from iavca.skeleton.poses import named_poses

    client, _ = cluster
    plan = tmp_path / "plan.toml"
    walking = str(named_poses()["walking"]).replace("\\", "/")
    plan.write_text(
        f'resolution = "small"\ndeformers = ["dqs"]\nmotions = [{{ file = "{walking}", stride = 15 }}]\n'
        '[[avatars]]\npreset = "female_small"\n'
    )
    out = tmp_path / "out"
    rows, failed = run_batch(plan, out, client=client, progress=False)
    assert failed == 0 and len(rows) == 1
    (name,) = _cases(out)
    meta = json.loads((out / "cases" / name / "case.json").read_text())
    assert meta["frames"] == 3 and meta["quality"]["bone_rigidity_error_mm"] < 1e-6
    assert meta["finishing"]["full"] >= 1 and meta["finishing"]["none"] == 0  # finished by default
    (series,) = (out / "cases" / name).glob("*.h5")
    with h5py.File(series) as h5:
        assert sorted(h5["geometry"]) == ["0", "1", "2"] and h5["geometry/2"].shape[1] == 3


def test_a_motion_driven_by_its_own_opensim_model(tmp_path, cluster):
    import lzma

    import numpy as np

    from iavca.skeleton.model import Skeleton
    from iavca.skeleton.motion import write_motion
    from iavca.skeleton.sweeps import composed_motion

    client, _ = cluster
    model = tmp_path / "pose2sim.osim"
    data = Path(__file__).parent / "data" / "osim" / "Model_Pose2Sim_simple.osim.xz"
    model.write_bytes(lzma.decompress(data.read_bytes()))
    user = Skeleton(model, check=False)
    times, values = composed_motion(user, 3)
    names = list(values)
    write_motion(
        tmp_path / "reach.mot", times, names, np.array([[user.info(n).from_si(v) for v in values[n]] for n in names]).T
    )
    plan = tmp_path / "plan.toml"
    plan.write_text(
        'resolution = "small"\ndeformers = ["dqs"]\n'
        'motions = [{ file = "reach.mot", osim = "pose2sim.osim", map = "pose2sim" }]\n'
        '[[avatars]]\npreset = "female_small"\n'
    )
    rows, failed = run_batch(plan, tmp_path / "out", client=client, progress=False)
    assert failed == 0 and rows[0]["frames"] == 3
    assert rows[0]["fidelity_deg"] <= 0.5 and rows[0]["inverted"] == 0
    # the body map must exist
    plan.write_text(plan.read_text().replace('map = "pose2sim"', 'map = "nosuchmap"'))
    with pytest.raises(InputError, match=r"motions\[0\]\.map"):
        read_plan(plan)


def test_a_motion_can_be_fast_and_says_so_as_a_boolean(tmp_path):
    from iavca.skeleton.poses import named_poses

    walking = str(named_poses()["walking"]).replace("\\", "/")
    plan = tmp_path / "plan.toml"
    body = 'resolution = "small"\nmotions = [{{ file = "{}", fast = {} }}]\n[[avatars]]\npreset = "female_small"\n'
    plan.write_text(body.format(walking, "true"))
    (case,) = read_plan(plan)
    assert case.motion["fast"] is True
    plan.write_text(body.format(walking, '"yes"'))
    with pytest.raises(InputError, match=r"motions\[0\]\.fast"):
        read_plan(plan)


def test_example_plan_parses(tmp_path):
    (tmp_path / "plan.toml").write_text(EXAMPLE_PLAN)
    cases = read_plan(tmp_path / "plan.toml")
    assert [c.key for c in cases] == [
        "female_small__dqs__sitting",
        "female_small__dqs__squatting",
        "tall_man__dqs__sitting",
        "tall_man__dqs__squatting",
    ]
    (tmp_path / "bad.toml").write_text('poses = ["sitting"]\n')
    with pytest.raises(InputError, match="no avatars"):
        read_plan(tmp_path / "bad.toml")


def test_small_plan_runs_and_resumes(tmp_path, cluster):
    client, _ = cluster
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    out = tmp_path / "out"
    rows, failed = run_batch(plan, out, client=client, progress=False)
    assert failed == 0 and len(rows) == 4
    assert _cases(out) == [
        "female_small__lbs__sitting",
        "female_small__lbs__standing",
        "male_average__lbs__sitting",
        "male_average__lbs__standing",
    ]
    for name in _cases(out):
        meta = json.loads((out / "cases" / name / "case.json").read_text())
        assert meta["content_hash"] and meta["quality"]["bone_rigidity_error_mm"] < 1e-6 and meta["frames"] == 1
        assert (out / "cases" / name / f"{name.split('__')[-1]}.vtu").is_file()
    with open(out / "summary.csv") as fh:
        summary = list(csv.DictReader(fh))
    assert len(summary) == 4
    for row in summary:  # every target figure of the quality table, per case
        assert (
            int(row["soft_nodes_inside_bone"]) >= 0
            and float(row["skin_repair_mm"]) >= 0.0
            and float(row["bone_rigidity_error_mm"]) < 1e-6
        )
        assert row["skin_nodes_inside_body"].isdigit()  # measured: the poses are finished
    assert (out / "summary.png").stat().st_size > 1000
    import matplotlib.pyplot as plt

    sheet = plt.imread(out / "contact_sheet.png")  # 2 avatars x 2 poses of 2.4 x 3.9 in at 110 dpi
    assert sheet.shape[:2] == (858, 528) and sheet[..., :3].std() > 0.05
    stamp = {n: os.stat(out / "cases" / n / "case.json").st_mtime_ns for n in _cases(out)}
    start = time.perf_counter()
    rows, failed = run_batch(plan, out, client=client, progress=False)  # resume: nothing to do
    assert failed == 0 and time.perf_counter() - start < 5.0
    assert stamp == {n: os.stat(out / "cases" / n / "case.json").st_mtime_ns for n in _cases(out)}


def test_a_failing_case_is_recorded_and_the_rest_runs(tmp_path, cluster):
    client, _ = cluster
    plan = tmp_path / "plan.toml"
    (tmp_path / "broken.k").write_text("*KEYWORD\n*NODE\n1,0,0,0\n*END\n")  # no elements: fails when loaded
    plan.write_text(
        'deformers = ["lbs"]\nposes = ["sitting"]\n'
        '[[avatars]]\npreset = "female_small"\n[[avatars]]\nfile = "broken.k"\n'
    )
    rows, failed = run_batch(plan, tmp_path / "out", client=client, progress=False)
    assert failed == 1
    meta = json.loads((tmp_path / "out" / "cases" / "broken__lbs__sitting" / "case.json").read_text())
    assert "broken.k" in meta["error"]
    assert "error" not in json.loads(
        (tmp_path / "out" / "cases" / "female_small__lbs__sitting" / "case.json").read_text()
    )


def test_a_killed_worker_leaves_every_case_complete_once(tmp_path, cluster):
    client, cluster_ = cluster
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN.replace('deformers = ["lbs"]', 'deformers = ["lbs", "dqs"]'))
    out = tmp_path / "out"
    result = {}
    runner = threading.Thread(
        target=lambda: result.update(zip(("rows", "failed"), run_batch(plan, out, client=client, progress=False)))
    )
    runner.start()
    deadline = time.time() + 120
    killed = False
    while time.time() < deadline and not killed:  # kill a worker while it works on a task
        busy = [w for w, tasks in client.processing().items() if tasks]
        if busy:
            time.sleep(2.0)
            for nanny in cluster_.workers.values():
                if nanny.worker_address in busy and nanny.process and nanny.process.process:
                    os.kill(nanny.process.process.pid, signal.SIGKILL)
                    killed = True
                    break
        time.sleep(0.2)
    runner.join(timeout=300)
    assert killed and not runner.is_alive()
    assert result["failed"] == 0
    names = _cases(out)
    assert len(names) == 8 and len(set(names)) == 8 and not [n for n in names if n.startswith(".")]
    for name in names:
        assert json.loads((out / "cases" / name / "case.json").read_text())["frames"] == 1


def test_a_worker_that_keeps_dying_fails_its_cases_and_the_rest_finish(tmp_path, cluster):
    """The worker running female_small's cases is killed every time it takes them (as an
    out-of-memory kill would): after ALLOWED_WORKER_DEATHS deaths dask gives up on that task
    (KilledWorker); its cases are recorded as failed with the reason, male_average's finish,
    summary.csv lists all, and no temporary folder is left."""
    import hashlib

    from iavca.batch.run import ALLOWED_WORKER_DEATHS

    client, cluster_ = cluster
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN.replace('poses = ["sitting", "standing"]', 'poses = ["standing"]'))
    out = tmp_path / "out"
    victim = read_plan(plan)[0]
    key = f"avatar-{hashlib.sha1(json.dumps(victim.avatar, sort_keys=True).encode()).hexdigest()[:8]}-lbs"
    result = {}
    runner = threading.Thread(
        target=lambda: result.update(zip(("rows", "failed"), run_batch(plan, out, client=client, progress=False)))
    )
    runner.start()
    kills, deadline = 0, time.time() + 240
    while runner.is_alive() and time.time() < deadline:
        for address, keys in client.processing().items():
            if key in keys:
                for nanny in cluster_.workers.values():
                    if nanny.worker_address == address and nanny.process and nanny.process.process:
                        os.kill(nanny.process.process.pid, signal.SIGKILL)
                        kills += 1
                time.sleep(1.0)  # let the scheduler see the death before looking again
        time.sleep(0.1)
    runner.join(timeout=120)
    assert not runner.is_alive() and kills >= ALLOWED_WORKER_DEATHS
    rows = {r["case"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert result["failed"] == 1 and len(rows) == 2
    assert "kept dying" in rows["female_small__lbs__standing"]["error"]
    assert rows["male_average__lbs__standing"]["error"] == "" and rows["male_average__lbs__standing"]["frames"] == "1"
    assert not [p for p in (out / "cases").iterdir() if p.name.startswith(".")]
    client.wait_for_workers(2, timeout=60)  # the cluster heals for the next test


def test_quality_targets_and_the_summary_picture(tmp_path):
    from iavca.batch.run import _summary_png
    from iavca.repositioning.targets import quality_targets

    targets = {t.field: t for t in quality_targets()}
    share = targets["share_sj_below_0_2"]
    assert share.met(0.0099) and not share.met(0.010009) and not share.met(float("nan"))
    assert share.label == "<= 1 %"
    assert targets["soft_volume_change"].met(-0.029) and not targets["soft_volume_change"].met(-0.031)
    assert targets["min_altitude_mm"].met(0.3) and not targets["min_altitude_mm"].met(0.29)
    rows = [
        {"case": "a", "inverted": 0, "share_sj_below_0_2": 0.004, "soft_volume_change": -0.01, "seconds": 3.0},
        {"case": "b", "error": "missing"},  # a failed case: grey, no figures
    ]
    _summary_png(tmp_path, rows)
    assert (tmp_path / "summary.png").stat().st_size > 10_000


def test_a_batch_on_its_own_cluster_prints_no_dask_log(tmp_path, capfd):
    from iavca.cli import main

    plan = tmp_path / "plan.toml"
    plan.write_text(
        'resolution = "small"\ndeformers = ["lbs"]\nposes = ["standing"]\n[[avatars]]\npreset = "female_small"\n'
    )
    code = main(["batch", str(plan), "-o", str(tmp_path / "out"), "--workers", "1"])
    captured = capfd.readouterr()
    assert code == 0
    assert "INFO" not in captured.err and "dashboard" not in captured.err and "Scheduler" not in captured.err
    log = (tmp_path / "out" / "dask.log").read_text()
    assert "Scheduler at" in log  # the scheduler's start, in the output directory's log instead
