"""Population batches on dask.distributed: avatars x poses/motions x deformers, resumable.

A plan (TOML, :mod:`iavca.batch.plan`) lists avatars, poses, motions and deformers. One task per
(avatar, deformer) makes the avatar on its worker, fits the deformer once and runs all of that
avatar's cases, so fits are never repeated and avatars never travel between workers. Every
case writes into a temporary directory that is renamed to ``OUTDIR/cases/<case>/`` only when
complete, with a ``case.json`` (inputs, iavca version, content hash, quality summary, timings,
or the error). A rerun skips cases whose hash matches; a worker killed mid-case leaves only a
temporary directory (removed at the next start) and dask runs the task again elsewhere; a task
whose workers keep dying (dask's ``KilledWorker``, as an out-of-memory kill gives) has its cases
recorded as failed with that reason, and the others finish.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import importlib.metadata
import io
import json
import logging
import math
import os
import shutil
import time
import traceback
from pathlib import Path

from ..avatars.load import load_avatar
from ..errors import InputError
from ..io.atomic import atomic_outputs
from ..repositioning.pipeline import finishing_on, stream_positions
from ..repositioning.targets import quality_targets
from .plan import EXAMPLE_PLAN, Case, read_plan  # noqa: F401 - EXAMPLE_PLAN and read_plan: the batch's API

log = logging.getLogger(__name__)

#: How many times the worker running an avatar's task may die before its cases are recorded as
#: failed (each death the task is run again on a fresh worker).
ALLOWED_WORKER_DEATHS = 3
#: The file in the output directory that receives dask's log of a run on its own cluster.
DASK_LOG = "dask.log"
#: The small picture of each pose case that the contact sheet is made of.
THUMBNAIL = "thumbnail.png"
#: The worst quality figures of a case, as ``case.json``'s ``quality`` and ``summary.csv`` name them.
QUALITY_FIELDS = (
    "inverted",
    "share_sj_below_0_2",
    "min_scaled_jacobian",
    "min_altitude_mm",
    "soft_volume_change",
    "bone_rigidity_error_mm",
    "soft_nodes_inside_bone",
    "skin_nodes_inside_body",
    "skin_faces_crossing",
    "skin_repair_mm",
    "volume_bulge_mm",
    "fidelity_deg",
)
#: The columns of ``summary.csv``.
SUMMARY_FIELDS = ("case", "avatar", "what", "deformer", "frames", *QUALITY_FIELDS, "seconds", "error")


def worst_quality(frames) -> dict:
    """The worst of each :data:`QUALITY_FIELDS` figure over a case's frame results."""
    inside = [f.quality.skin_nodes_inside_body for f in frames if f.quality.skin_nodes_inside_body is not None]
    crossing = [f.quality.skin_faces_crossing for f in frames if f.quality.skin_faces_crossing is not None]
    return {
        "inverted": max(f.quality.n_inverted for f in frames),
        "share_sj_below_0_2": max(f.quality.share_sj_below_threshold for f in frames),
        "min_scaled_jacobian": min(f.quality.scaled_jacobian_min for f in frames),
        "min_altitude_mm": min(f.quality.min_altitude_mm for f in frames),
        "soft_volume_change": max((f.quality.soft_volume_change for f in frames), key=abs),
        "bone_rigidity_error_mm": max(f.quality.bone_rigidity_error_mm for f in frames),
        "soft_nodes_inside_bone": max(f.quality.soft_nodes_inside_bone for f in frames),
        "skin_nodes_inside_body": max(inside, default=None),
        "skin_faces_crossing": max(crossing, default=None),
        "skin_repair_mm": max(f.skin_repair_mm for f in frames),
        "volume_bulge_mm": max((f.bulge_mm for f in frames), key=abs),
        "fidelity_deg": max((f.fidelity.worst_deg for f in frames if f.fidelity is not None), default=None),
    }


def case_dir(out: Path, case: Case) -> Path:
    """``OUTDIR/cases/<case key>``; :class:`InputError` if that would lie anywhere else (the
    plan's names are checked to be plain names, this is the second guard)."""
    cases = (Path(out) / "cases").resolve()
    target = (cases / case.key).resolve()
    if target.parent != cases:
        raise InputError(
            "a case directory would lie outside the output folder",
            field="case",
            expected=f"inside {cases}",
            actual=str(target),
        )
    return target


def is_done(case: Case, out: Path) -> bool:
    """True if the case's directory holds a complete result for these inputs."""
    meta = case_dir(out, case) / "case.json"
    try:
        data = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    return data.get("content_hash") == case.content_hash() and "error" not in data


def run_avatar(cases: list[Case], out: str) -> list[dict]:
    """Worker task: make the avatar, fit once, run every case not done yet; one summary each."""
    out = Path(out)
    todo = [c for c in cases if not is_done(c, out)]
    if not todo:
        return []
    start = time.perf_counter()
    from ..repositioning.pipeline import prepare

    summaries = []
    try:
        model = load_avatar(todo[0].avatar, todo[0].resolution)
        work = out / "cases" / f".{todo[0].avatar_name}__{todo[0].deformer.replace('+', '-')}.fit-{os.getpid()}"
        work.mkdir(parents=True, exist_ok=True)
        finishing = any(finishing_on(fast=_fast(c)) for c in todo)
        rep = prepare(model, work, deformer=todo[0].deformer, finishing=finishing)
        fit_s = time.perf_counter() - start
    except Exception as exc:  # noqa: BLE001 - recorded per case; the batch goes on
        return [_write_case(c, out, None, error=exc, timings={}) for c in todo]
    for case in todo:
        t = time.perf_counter()
        try:
            summaries.append(
                _write_case(case, out, _run_case(case, rep), model=model, timings={"fit_s": fit_s}, started=t)
            )
        except Exception as exc:  # noqa: BLE001
            summaries.append(_write_case(case, out, None, error=exc, timings={"fit_s": fit_s}))
    shutil.rmtree(work, ignore_errors=True)
    return summaries


def _run_case(case: Case, rep):
    """(times, frame results as they are computed: an iterator) of one case."""
    from ..repositioning.pipeline import motion_frames, pose_frames

    if case.pose:
        times, frames = pose_frames(rep.skeleton, case.pose)
    else:
        coordinate_map = case.motion.get("map")
        if "osim" in case.motion:  # the user's model drives; its body map replaces the coordinate map
            rep, coordinate_map = rep.driven_by(case.motion["osim"], case.motion.get("map")), None
        times, frames = motion_frames(
            rep.skeleton, case.motion["file"], map_name=coordinate_map, stride=int(case.motion.get("stride", 1))
        )
    finishing = finishing_on(fast=_fast(case))
    return times, rep.poses(
        (f.values for f in frames), [case.what] * len(frames), improve=finishing, skin_contact=finishing
    )


def _fast(case: Case) -> bool:
    """Whether a case's frames get skinning and repair only (a motion's ``fast = true``)."""
    return bool(case.motion is not None and case.motion.get("fast", False))


def _write_case(
    case: Case,
    out: Path,
    result,
    *,
    model=None,
    error: Exception | None = None,
    timings: dict,
    started: float | None = None,
) -> dict:
    """Write a case atomically: everything into a temporary directory, then one rename."""
    final = case_dir(out, case)
    tmp = final.parent / f".{case.key}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    summary = {"case": case.key, "avatar": case.avatar_name, "what": case.what, "deformer": case.deformer, "frames": 0}
    meta = {"inputs": case.inputs(), "iavca": importlib.metadata.version("iavca"), "content_hash": case.content_hash()}
    if error is None:
        times, results = result
        frames = []  # the frame results; a motion's without their positions, which stream to its XDMF
        _write_outputs(case, tmp, model, times, stream_positions(results, frames, keep_positions=bool(case.pose)))
        worst = worst_quality(frames)
        timings = {**timings, "case_s": time.perf_counter() - started if started else 0.0}
        finishing = {how: sum(f.finishing == how for f in frames) for how in ("full", "carried", "none")}
        meta.update(quality=worst, frames=len(frames), finishing=finishing, timings=timings)
        summary.update(frames=len(frames), **worst, seconds=round(timings["case_s"], 2))
    else:
        meta.update(error="".join(traceback.format_exception_only(type(error), error)).strip(), timings=timings)
        summary.update(error=meta["error"])
    (tmp / "case.json").write_text(json.dumps(meta, indent=1))
    shutil.rmtree(final, ignore_errors=True)  # an older result for other inputs
    os.replace(tmp, final)
    return summary


def _write_outputs(case: Case, where: Path, model, times, positions) -> None:
    """Write the case's model files from ``positions`` (an iterator of (N, 3) node positions,
    one per frame), which is consumed in every case."""
    from ..io import write_model

    if not case.outputs.get("vtu", True):
        for _ in positions:
            pass
        return
    if case.pose:
        posed = model.with_nodes(list(positions)[0])
        write_model(posed, where / f"{case.what}.vtu")
        if case.outputs.get("png"):
            from ..avatars.views import render_avatar, render_thumbnail

            render_avatar(posed, where / f"{case.what}.png", title=case.key)
            render_thumbnail(posed, where / THUMBNAIL, title=case.what)
    else:
        from ..io.xdmf_series import write_series

        write_series(where / f"{case.what}.xdmf", model.tets, model.labels, times, positions)


def clean_partial(out: Path) -> int:
    """Remove temporary case directories left by workers that died; returns how many."""
    n = 0
    for p in (out / "cases").glob(".*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n


def write_summary(out: Path, cases: list[Case]) -> list[dict]:
    """``summary.csv`` (one row per case, read back from the case directories) and
    ``summary.png`` (each case's worst figures against the quality targets)."""
    rows = []
    for c in cases:
        try:
            meta = json.loads((out / "cases" / c.key / "case.json").read_text())
        except (OSError, ValueError):
            rows.append(
                {"case": c.key, "avatar": c.avatar_name, "what": c.what, "deformer": c.deformer, "error": "missing"}
            )
            continue
        q = meta.get("quality", {})
        row = {
            "case": c.key,
            "avatar": c.avatar_name,
            "what": c.what,
            "deformer": c.deformer,
            "frames": meta.get("frames", 0),
        }
        row.update({k: "" if q.get(k) is None else q[k] for k in QUALITY_FIELDS})
        row.update(seconds=meta.get("timings", {}).get("case_s", ""), error=meta.get("error", ""))
        rows.append(row)
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=SUMMARY_FIELDS, lineterminator="\r\n")
    writer.writeheader()
    writer.writerows({k: r.get(k, "") for k in SUMMARY_FIELDS} for r in rows)
    with atomic_outputs(out / "summary.csv", overwrite=True) as staged:
        staged.path.write_text(text.getvalue(), newline="")
    _summary_png(out, rows)
    _contact_sheet(out, cases, rows)
    return rows


def _figure(row: dict, field: str) -> float:
    """A row's figure as a float (NaN when the case did not record it)."""
    try:
        return float(row.get(field, ""))
    except (TypeError, ValueError):
        return math.nan


def _bars(ax, values: list[float], colours, labels: list[str]) -> None:
    """Horizontal bars of ``values`` (one per case, NaN drawn as none) in ``colours``, each
    labelled at its end."""
    ax.barh(range(len(values)), [0.0 if math.isnan(v) else v for v in values], color=colours)
    for k, (v, label) in enumerate(zip(values, labels)):
        ax.text(0.0 if math.isnan(v) else v, k, label, va="center", fontsize=6)
    ax.tick_params(axis="x", labelsize=7)


def _summary_png(out: Path, rows: list[dict]) -> None:
    """``summary.png``: one panel per quality target (:mod:`iavca.repositioning.targets`) and
    one for the seconds, a bar per case: its worst figure over its frames, red where it
    misses the target (dashed line), grey where the case failed or did not record it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = quality_targets()
    cases = [r["case"] for r in rows]
    fig, axes = plt.subplots(
        1, len(targets) + 1, figsize=(2.7 * (len(targets) + 1) + 2.0, 1.2 + 0.22 * len(rows)), sharey=True
    )
    y = range(len(rows))
    for ax, t in zip(axes, targets):
        values = [_figure(r, t.field) * t.unit_scale for r in rows]
        colours = [
            "#bbbbbb" if r.get("error") or math.isnan(v) else ("#4f81bd" if t.met(v / t.unit_scale) else "#c0504d")
            for r, v in zip(rows, values)
        ]
        _bars(ax, values, colours, [" n/a" if math.isnan(v) else f" {v:.4g}" for v in values])
        for bound in (t.low, t.high, -t.high if t.symmetric else None):
            if bound is not None:
                ax.axvline(bound * t.unit_scale, color="black", linestyle="--", linewidth=0.8)
        if not t.symmetric:
            ax.set_xlim(left=0.0, right=max([1.0, *(1.15 * v for v in values if not math.isnan(v))]))
        ax.set_title(f"{t.title}\ntarget {t.label}", fontsize=8)
        ax.set_xlabel(t.unit or "count", fontsize=7)
    seconds = [_figure(r, "seconds") for r in rows]
    _bars(axes[-1], seconds, "#9bbb59", ["" if math.isnan(v) else f" {v:.0f}" for v in seconds])
    axes[-1].set_title("time per case", fontsize=8)
    axes[-1].set_xlabel("s", fontsize=7)
    axes[0].set_yticks(list(y), cases, fontsize=7)
    axes[0].invert_yaxis()
    fig.suptitle("worst figure of each case; red: misses the target, grey: failed or not recorded", fontsize=9)
    fig.tight_layout()
    with atomic_outputs(out / "summary.png", overwrite=True) as staged:
        fig.savefig(staged.path, dpi=120)
    plt.close(fig)


def _contact_sheet(out: Path, cases: list[Case], rows: list[dict]) -> None:
    """``contact_sheet.png``: the thumbnails of the pose cases, one row per avatar and one
    column per pose (deformers side by side), each titled with its worst quality figures.
    Written only when the plan asked for pictures."""
    tiles = [(c, r) for c, r in zip(cases, rows) if c.pose and (out / "cases" / c.key / THUMBNAIL).is_file()]
    if not tiles:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    avatars = list(dict.fromkeys(c.avatar_name for c, _ in tiles))
    columns = list(dict.fromkeys((c.pose, c.deformer) for c, _ in tiles))
    fig, axes = plt.subplots(
        len(avatars), len(columns), figsize=(2.4 * len(columns), 3.9 * len(avatars)), squeeze=False
    )
    for ax in axes.ravel():
        ax.axis("off")
    for c, r in tiles:
        ax = axes[avatars.index(c.avatar_name), columns.index((c.pose, c.deformer))]
        ax.imshow(plt.imread(out / "cases" / c.key / THUMBNAIL))
        share = float(r["share_sj_below_0_2"]) * 100 if r.get("share_sj_below_0_2") != "" else float("nan")
        ax.set_title(
            f"{c.avatar_name}\n{c.pose} ({c.deformer})\ninverted {r.get('inverted')}, SJ<0.2 {share:.2f} %", fontsize=7
        )
    fig.tight_layout()
    with atomic_outputs(out / "contact_sheet.png", overwrite=True) as staged:
        fig.savefig(staged.path, dpi=110)
    plt.close(fig)


def _task_error(exc: Exception) -> Exception:
    """What a case's record says when its whole task died (dask's KilledWorker names the task)."""
    if type(exc).__name__ == "KilledWorker":
        return RuntimeError(f"the workers running this avatar's cases kept dying (killed, e.g. out of memory): {exc}")
    return exc


def start_client(workers: int, scheduler: str | None):
    """A dask client: on ``scheduler`` (tcp://HOST:PORT) or a new LocalCluster of ``workers``
    single-threaded worker processes with BLAS threads pinned to 1."""
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler), None
    dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None})
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    dask.config.set({"distributed.nanny.environ": env})
    # a task whose worker died this many times is given up (KilledWorker) and its cases recorded
    # as failed: a worker killed by the system for memory would be killed again
    dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_WORKER_DEATHS - 1})
    # the worker processes log warnings only (on the terminal: their stderr is ours); this
    # process's dask log is left to dask_logs_to (silence_logs would reset its handler to WARNING)
    dask.config.set({"distributed.nanny.pre-spawn-environ.DASK_LOGGING__DISTRIBUTED": "warning"})
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": ":0"},  # no dashboard; its HTTP routes on a free port, not 8787
        silence_logs=False,
    )
    return Client(cluster), cluster


def run_batch(
    plan: str | Path,
    out: str | Path,
    *,
    workers: int = 2,
    scheduler: str | None = None,
    progress: bool = True,
    client=None,
) -> tuple[list[dict], int]:
    """Run a plan; returns (summary rows, number of failed cases). Unless ``client`` is given,
    dask's log in this process goes to ``OUTDIR/dask.log`` while the batch runs."""
    cases = read_plan(plan)
    out = Path(out)
    (out / "cases").mkdir(parents=True, exist_ok=True)
    removed = clean_partial(out)
    if removed:
        log.info("removed %d partial case directories of an interrupted run", removed)
    groups: dict[tuple, list[Case]] = {}
    for c in cases:
        groups.setdefault((json.dumps(c.avatar, sort_keys=True), c.deformer), []).append(c)
    pending = {k: g for k, g in groups.items() if not all(is_done(c, out) for c in g)}
    skipped = sum(len(g) for g in groups.values()) - sum(len(g) for g in pending.values())
    log.info(
        "%d cases: %d done already, %d to run in %d avatar tasks",
        len(cases),
        skipped,
        len(cases) - skipped,
        len(pending),
    )
    own = None
    with contextlib.ExitStack() as stack:
        if client is None and pending:
            stack.enter_context(dask_logs_to(out / DASK_LOG))
            client, own = start_client(workers, scheduler)
        _run_pending(client, own, pending, cases, out, skipped, progress)
    clean_partial(out)  # what workers killed on the way left behind
    rows = write_summary(out, cases)
    failed = sum(1 for r in rows if r.get("error"))
    return rows, failed


@contextlib.contextmanager
def dask_logs_to(path: Path):
    """dask's and distributed's log records (the scheduler's start, the workers' registration:
    INFO) go to the file ``path`` instead of the terminal while the block runs."""
    handler = logging.FileHandler(path, encoding="utf-8", delay=True)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    loggers = [logging.getLogger(name) for name in ("distributed", "dask")]
    saved = [(lg.propagate, lg.level) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.propagate = False
        lg.setLevel(logging.INFO)
    try:
        yield path
    finally:
        for lg, (propagate, level) in zip(loggers, saved):
            lg.removeHandler(handler)
            lg.propagate, lg.level = propagate, level
        handler.close()


def _run_pending(client, own, pending: dict, cases: list[Case], out: Path, skipped: int, progress: bool) -> None:
    """Submit one task per pending (avatar, deformer) group and record each as it completes."""
    from dask.distributed import as_completed
    from rich.progress import Progress

    try:
        if pending:
            futures = [
                client.submit(
                    run_avatar,
                    g,
                    str(out),
                    key=f"avatar-{hashlib.sha1(k[0].encode()).hexdigest()[:8]}-{k[1]}",
                    pure=False,
                )
                for k, g in pending.items()
            ]
            group_of = dict(zip(futures, pending.values()))
            with Progress(disable=not progress, transient=True) as bar:
                task = bar.add_task("cases", total=len(cases), completed=skipped)
                for future in as_completed(futures):
                    try:
                        bar.advance(task, len(future.result()))
                    except Exception as exc:  # noqa: BLE001 - the task died (KilledWorker: its workers kept dying)
                        failed_cases = [c for c in group_of[future] if not is_done(c, out)]
                        log.error("%d cases failed: %s", len(failed_cases), exc)
                        for c in failed_cases:
                            _write_case(c, out, None, error=_task_error(exc), timings={})
                        bar.advance(task, len(failed_cases))
    finally:
        if own is not None:
            client.close()
            own.close()
