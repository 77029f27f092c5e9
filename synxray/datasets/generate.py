"""Run a dataset plan: local worker processes or a Dask cluster, resumable.

Execution
---------
A task (one CT series and a block of views, or a block of radiographs) is run
by :func:`run_task`: it renders all its views in one
:meth:`synxray.Projector.sweep` of the resident volume (the projector is kept
per worker process, so later tasks of the same series reuse it), turns them
into the fluoroscopy look ``255 - rint(clip(I, 0, 255))``, cuts the planned
crops, writes every PNG atomically and returns the task's manifest records
with their sha256 checksums.  The driver writes each finished task's records
to ``.work/parts/<task>.jsonl`` (atomically); a rerun skips tasks that have a
part, so a killed run resumes where it stopped.  A part is checked before it is
trusted (:func:`part_problem`: its records are the task's, its files exist with the
recorded sha256); a damaged one is moved to ``.work/damaged/`` with a one-line note
naming it, and its task runs again.  When all parts exist the manifest is assembled
in plan order and ``dataset.json`` is written last.  A rerun of a finished build
checks every file against the manifest (sha256) before it says there is nothing to do.

Parallelism: ``workers=1`` runs in the calling process; more start that many
``spawn`` worker processes (Warp CPU launches run on one thread, and Warp is
not thread safe, so processes, not threads).  Workers ignore Ctrl-C (the
driver stops them) and exit on their own when the driver dies
(:mod:`synxray.datasets.lock`); one build at a time holds a folder
(``.work/lock``, stale locks are taken over with a message).  ``scheduler="tcp://..."`` sends
the tasks to a Dask distributed cluster instead; its workers must see the
output folder (a shared file system) and have synxray installed.  Within one
process a lock serialises tasks, so a Dask worker with several threads is
safe too.

Crops inside the body: a planned crop has candidate boxes (the first is the
seeded box of old); the worker takes the first whose input patch is at least
``min_body`` body (pixels darker than ``255 - body_level`` in the fluoroscopy
look, i.e. ``I > body_level``), else the passing box nearest the first
candidate found by an exhaustive search (:func:`choose_box`), and records the
box and its ``body_fraction``.  The choice depends only on the
plan and the rendered view, so it is as reproducible as the pixels.

Physics model (``model="physics"`` in the config): views are rendered one at
a time by a resident :class:`synxray.carm.physics.PhysicsProjector` of the
fitted HU volume through :func:`physics_geometry` (parallel, the projector's
rays and bins), each with its planned noise seed, in the fluoroscopy look
``255 - rint(255 * window(-log(I / I0)))`` (:func:`physics_views`).  The
path lengths do not depend on the thread count, so neither do the bytes.

Reproducibility: the bytes depend only on the plan and the renderer.  With
``backend="warp"`` on the CPU a view is summed serially, so results do not
depend on the number or kind of workers; ``backend="numba"`` sums per thread
chunk, so its last float bits can change with the thread count.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np

from synxray._shared.atomic import sweep_temporaries, sync_files
from synxray.datasets.lock import BuildLock, orphaned, start_orphan_watch
from synxray.datasets.manifest import (
    FORMAT,
    TMP_SUFFIX,
    dumps_record,
    read_header,
    sha256_bytes,
    sha256_file,
    verify_dataset,
    write_bytes_atomic,
    write_json_atomic,
    write_png,
)

__all__ = [
    "run_task",
    "prepare_volumes",
    "build",
    "check_output",
    "part_problem",
    "fluoroscopy",
    "physics_geometry",
    "physics_views",
]

_LOCK = threading.Lock()
_PROJECTORS: dict = {}
_RADIOGRAPHS: dict = {}


def fluoroscopy(views) -> np.ndarray:
    """Fluoroscopy look of float intensities: ``255 - rint(clip(I, 0, 255))`` as ``uint8`` (SPEC 4)."""
    arr = np.asarray(views, dtype=np.float32)
    return (255 - np.rint(np.clip(arr, 0, 255))).astype(np.uint8)


def _projector(path, digest, backend, device, size, splat):
    key = (str(path), digest, backend, device, size, splat)  # the digest guards against a path reused for another CT
    proj = _PROJECTORS.get(key)
    if proj is None:
        from synxray.parallel.projector import Projector

        vol = np.load(path, allow_pickle=False)
        proj = Projector(vol, backend=backend, device=device, detector_shape=(size, size), splat=splat)
        while len(_PROJECTORS) >= 2:  # keep at most two volumes resident per process
            _PROJECTORS.pop(next(iter(_PROJECTORS)))
        _PROJECTORS[key] = proj
    return proj


def _physics_projector(path, digest, spacing, device, physics):
    """A resident :class:`~synxray.carm.physics.PhysicsProjector` of a fitted HU volume (cached per process)."""
    key = (
        str(path),
        digest,
        tuple(spacing),
        device,
        physics["kvp"],
        physics["mas"],
        physics["noise"],
        str(physics["window"]),
    )
    proj = _PROJECTORS.get(key)
    if proj is None:
        from synxray.carm.physics import PhysicsProjector

        hu = np.load(path, allow_pickle=False)
        window = physics["window"] if isinstance(physics["window"], list) else None
        proj = PhysicsProjector(
            hu,
            spacing,
            kvp=physics["kvp"],
            mas=physics["mas"],
            noise=physics["noise"],
            look="fluoroscopy",
            window=window,
            device=device,
        )
        while len(_PROJECTORS) >= 2:
            _PROJECTORS.pop(next(iter(_PROJECTORS)))
        _PROJECTORS[key] = proj
    return proj


def physics_geometry(angles, size: int, pitch: float):
    """The parallel :class:`~synxray.carm.Geometry` of a dataset view: the Projector's rays and bins.

    ``size x size`` pixels of ``pitch`` mm (the fitted voxel pitch) centred on
    the volume centre, pose ``(primary, secondary) = (tx, ty)``: with
    spacing = pitch this is the thesis projector at ``(tx, ty)`` with
    ``detector_shape=(size, size)`` (docs/carm.md, "Cone beam and parallel").
    """
    from synxray.carm.geometry import Geometry

    return Geometry(
        detector_shape=(size, size),
        pixel_pitch=(pitch, pitch),
        primary=float(angles[0]),
        secondary=float(angles[1]),
        projection="parallel",
    )


def physics_views(proj, angles, seeds, size: int, pitch: float) -> np.ndarray:
    """Physics views in the dataset's 8-bit fluoroscopy look (bone dark, air 255), uint8 (V, size, size).

    View ``v`` is rendered alone with noise seed ``seeds[v]``, so its pixels
    do not depend on the other views of the task.
    """
    out = np.empty((len(angles), size, size), dtype=np.uint8)
    for v, (ang, sd) in enumerate(zip(angles, seeds)):
        # the view is on the projector's device: one copy to the host (a CUDA tensor has no .numpy())
        img = proj.sweep([physics_geometry(ang, size, pitch)], seed=int(sd))[0][0].cpu().numpy()
        out[v] = np.rint(np.clip(img.astype(np.float64) * 255.0, 0, 255)).astype(np.uint8)
    return out


def _radiograph(path, size):
    key = (str(path), size)
    img = _RADIOGRAPHS.get(key)
    if img is None:
        from synxray.datasets.sources import read_radiograph
        from synxray.degrade import resize

        img = resize(read_radiograph(path), (size, size), "pil_bicubic")
        while len(_RADIOGRAPHS) >= 64:
            _RADIOGRAPHS.pop(next(iter(_RADIOGRAPHS)))
        _RADIOGRAPHS[key] = img
    return img


def run_task(task: dict, ctx: dict) -> list[dict]:
    """Render, cut and write one task; returns its records with ``sha256`` filled in.

    Parameters
    ----------
    task : dict
        A task of :class:`synxray.datasets.recipes.Plan`.
    ctx : dict
        ``root`` (output folder), ``image_size``, and ``volumes`` (fitted
        volume path per series), ``volume_sha256`` (their voxel digests),
        ``backend``, ``device``, ``splat`` for CT recipes, or ``images_dir``
        for radiographs; ``crop_body`` (``min_fraction``, ``level``) when
        crops have candidate boxes.
    """
    from synxray.degrade import downscale

    if task.get("recipe") == "carm":  # C-arm views with pose and labels (synxray.datasets.carm_plan)
        from synxray.datasets.carm_plan import run_carm_task

        return run_carm_task(task, ctx, _LOCK)
    with _LOCK:
        size = int(ctx["image_size"])
        if task.get("angles") and ctx.get("model", "lut") == "physics":
            s = task["series"]
            pitch = ctx["pitch"][s]
            proj = _physics_projector(
                ctx["hu_volumes"][s], ctx["hu_sha256"][s], (pitch,) * 3, ctx["device"], ctx["physics"]
            )
            views = physics_views(
                proj, task["angles"], task.get("noise_seeds") or [0] * len(task["angles"]), size, pitch
            )
        elif task.get("angles"):
            s = task["series"]
            proj = _projector(
                ctx["volumes"][s],
                ctx["volume_sha256"][s],
                ctx["backend"],
                ctx["device"],
                size,
                ctx.get("splat", "nearest"),
            )
            views = fluoroscopy(proj.sweep(task["angles"]).cpu().numpy())
        else:
            views = [_radiograph(Path(ctx["images_dir"]) / name, size) for name in task["images"]]
        root = Path(ctx["root"])
        sums, chosen = {}, {}
        for f in task["files"]:
            img = views[f["view"]]
            box = f["box"]
            if f.get("candidates"):
                key = tuple(f["crop_id"])
                if key not in chosen:
                    chosen[key] = choose_box(views[f["body_view"]], f["candidates"], **ctx["crop_body"])
                box = chosen[key][0]
            if box is not None:
                top, left, h, w = box
                img = img[top : top + h, left : left + w]
            if f["lr"] is not None:
                img = downscale(np.ascontiguousarray(img), f["lr"], 4)
            if orphaned():  # the driver died: its successor may own the folder now
                raise SystemExit("synxray dataset worker: the build that started me is gone; stopping")
            sums[f["path"]] = write_png(root / f["path"], np.ascontiguousarray(img), durable=False)
        sync_files([root / f["path"] for f in task["files"]])  # one flush per task, before the driver records it
    out = []
    for r in task["records"]:
        r = dict(r)
        key = (r.get("pair"), r.get("crop"))
        if key in chosen:
            r["box"], r["body_fraction"] = chosen[key]
        r["sha256"] = {k: sums[p] for k, p in r["files"].items()}
        out.append(r)
    return out


def body_fraction(patch, level: int) -> float:
    """Fraction of ``patch`` (fluoroscopy look, uint8) that is body: pixels below ``255 - level``."""
    patch = np.asarray(patch)
    return float(np.count_nonzero(patch < 255 - int(level))) / patch.size


def choose_box(view, candidates, min_fraction: float, level: int):
    """A box of ``view`` whose body fraction is at least ``min_fraction``.

    The first such candidate (seeded, in order); if none passes, the box of
    that size anywhere in the view that passes and lies nearest the first
    candidate (ties: smaller top, then left); if no box passes, the one with
    the most body, nearest the first candidate.  So a crop is below the
    threshold only when every box of its size is.

    Returns ``(box, fraction)``; the fraction is rounded to 6 decimals (as recorded).
    """
    for box in candidates:
        top, left, h, w = box
        frac = round(body_fraction(view[top : top + h, left : left + w], level), 6)
        if frac >= min_fraction:
            return list(box), frac
    top0, left0, h, w = candidates[0]
    body = (np.asarray(view) < 255 - int(level)).astype(np.int64)
    ii = np.zeros((body.shape[0] + 1, body.shape[1] + 1), dtype=np.int64)
    ii[1:, 1:] = body.cumsum(0).cumsum(1)  # integral image: box sums in O(1)
    sums = ii[h:, w:] - ii[:-h, w:] - ii[h:, :-w] + ii[:-h, :-w]  # [top, left] -> body pixels of the box
    frac = np.round(sums / float(h * w), 6)
    ok = frac >= min_fraction
    pick = ok if ok.any() else frac == frac.max()
    tops, lefts = np.nonzero(pick)
    d = (tops - top0) ** 2 + (lefts - left0) ** 2
    k = int(np.lexsort((lefts, tops, d))[0])
    t, l = int(tops[k]), int(lefts[k])
    return [t, l, h, w], float(frac[t, l])


def prepare_volumes(
    cts, work: Path, image_size: int, log=None, view: str = "slice", fit: str = "diagonal", model: str = "lut"
) -> list[dict]:
    """Load every CT once and store its fitted volume under ``work/volumes``.

    ``model="physics"`` also stores the fitted HU volume (float32,
    ``ct<i>_hu.npy``, :func:`synxray.datasets.sources.fit_hu_volume`) and the
    fitted voxel pitch in mm.

    Returns
    -------
    list of dict
        Per series: ``path`` of the fitted ``.npy``, ``shape`` (as loaded),
        ``spacing``, ``fitted_shape``, ``sha256`` of the fitted voxels and the
        loader's ``patient`` id (or None); with ``model="physics"`` also
        ``hu_path``, ``hu_sha256`` and ``pitch_mm``.  Kept in ``ct<i>.json``
        beside the volume, so a resumed run does not read the CT again.
    """
    from synxray.datasets.sources import fit_hu_volume, fit_volume, fitted_pitch, load_ct_source

    physics = model == "physics"

    vdir = Path(work) / "volumes"
    vdir.mkdir(parents=True, exist_ok=True)
    out = []
    for s, spec in enumerate(cts):
        npy, meta_path, hu_npy = vdir / f"ct{s}.npy", vdir / f"ct{s}.json", vdir / f"ct{s}_hu.npy"
        meta = None
        if npy.is_file() and meta_path.is_file():
            meta = json.loads(meta_path.read_text())
            if (meta.get("ct"), meta.get("image_size"), meta.get("view"), meta.get("fit")) != (
                str(spec),
                image_size,
                view,
                fit,
            ):
                meta = None
            elif physics and not ("hu_sha256" in meta and hu_npy.is_file()):
                meta = None
        if meta is None:
            if log:
                log(f"loading {spec} ...")
            if physics:
                gray, spacing, patient, hu = load_ct_source(spec, view, hu=True)
            else:
                gray, spacing, patient = load_ct_source(spec, view)
            fitted = fit_volume(gray, spacing, image_size, fit)
            buf = io.BytesIO()
            np.save(buf, fitted, allow_pickle=False)
            write_bytes_atomic(npy, buf.getvalue())
            meta = {
                "ct": str(spec),
                "image_size": image_size,
                "view": view,
                "fit": fit,
                "shape": list(gray.shape),
                "spacing": list(spacing),
                "fitted_shape": list(fitted.shape),
                "sha256": sha256_bytes(np.ascontiguousarray(fitted).tobytes()),
                "patient": patient,
            }
            if physics:
                fitted_hu = fit_hu_volume(hu, spacing, image_size, fit)
                buf = io.BytesIO()
                np.save(buf, fitted_hu, allow_pickle=False)
                write_bytes_atomic(hu_npy, buf.getvalue())
                meta.update(
                    hu_sha256=sha256_bytes(fitted_hu.tobytes()),
                    pitch_mm=fitted_pitch(gray.shape, spacing, fitted.shape),
                )
            write_json_atomic(meta_path, meta)
        meta = dict(meta, path=str(npy))
        if physics:
            meta["hu_path"] = str(hu_npy)
        out.append(meta)
    return out


def _sweep_tmp(root: Path) -> int:
    n = 0
    for p in root.rglob("*" + TMP_SUFFIX):
        if p.is_file():
            p.unlink()
            n += 1
    return n


def check_output(root) -> str:
    """State of an output folder: ``"new"``, ``"partial"`` or ``"complete"``.

    Raises
    ------
    ValueError
        If ``root`` is a file, or a non-empty folder that is not a synxray dataset.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"output {str(root)!r} exists and is not a folder")
    if not root.exists() or not any(root.iterdir()):
        return "new"
    if (root / "dataset.json").is_file():
        return "complete"
    if (root / ".work" / "plan.json").is_file() or (root / ".work").is_dir():
        return "partial"
    raise ValueError(f"output folder {str(root)!r} is not empty and holds no synxray dataset; use a new folder")


def _execute(todo, ctx, workers, scheduler, on_done, timeout=20.0):
    if scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise ValueError("--scheduler needs dask distributed: pip install 'dask[distributed]'") from None
        try:
            client = Client(scheduler, timeout=f"{float(timeout)}s")
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"cannot reach the Dask scheduler at {scheduler!r} ({exc})") from None
        try:
            tag = f"{os.getpid()}-{time.time_ns()}"
            futs = {client.submit(run_task, t, ctx, pure=False, key=f"synxray-{t['id']}-{tag}"): t for t in todo}
            for fut in as_completed(futs):
                on_done(futs[fut], fut.result())
        finally:
            client.close()
        return
    workers = min(workers, len(todo))
    if workers <= 1:
        for t in todo:
            on_done(t, run_task(t, ctx))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context("spawn"),
        initializer=_init_worker,
        initargs=(max(1, (os.cpu_count() or 1) // workers), os.getpid()),
    )
    try:
        futs = {pool.submit(run_task, t, ctx): t for t in todo}
        for fut in as_completed(futs):
            on_done(futs[fut], fut.result())
    except BaseException:
        # Ctrl-C or a failed task: stop now rather than wait for the running tasks (their files are
        # atomic and unrecorded, so a resumed build redoes them)
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        # a worker terminated mid-write leaves its temporary file: nothing partial may stay behind
        sweep_temporaries(ctx["root"])
        raise
    pool.shutdown(wait=True)


def _init_worker(threads: int, parent_pid: int) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the driver handles it
    start_orphan_watch(parent_pid)
    os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # torch is a dependency; keep the worker alive regardless
        pass


def _sort_key(r):
    return (0 if r["split"] == "train" else 1, r.get("pair", r.get("index", r.get("group", 0))), r.get("crop", 0))


def build(
    plan,
    root,
    *,
    volumes=None,
    images_dir=None,
    workers=1,
    scheduler=None,
    scheduler_timeout=20.0,
    progress=True,
    log=None,
    on_task=None,
    lock_held=False,
) -> dict:
    """Build (or resume) the dataset of ``plan`` in ``root``.

    Parameters
    ----------
    plan : synxray.datasets.recipes.Plan
    root : path
        Output folder: new, empty, or a partial build of the same plan.
    volumes : list of dict, optional
        :func:`prepare_volumes` output (CT recipes).
    images_dir : path, optional
        Radiograph folder (``xray``).
    workers : int
        Local worker processes (ignored with ``scheduler``).
    scheduler : str, optional
        Dask scheduler address.
    scheduler_timeout : float
        Seconds to wait for the scheduler.
    progress : bool
        Show a tqdm bar (images per second) on stderr.
    log : callable, optional
        Receives one-line messages.
    on_task : callable, optional
        Called as ``on_task(seconds_since_start, n_views)`` when a task finishes (for timing).
    lock_held : bool
        The caller already holds ``root/.work/lock`` (:class:`BuildLock`);
        otherwise ``build`` takes it for the run.

    Returns
    -------
    dict
        ``state`` ("built", "resumed" or "complete"), ``views``, ``files``,
        ``tasks_run``, ``seconds`` and ``images_per_s`` (rendered views per
        second of this run).

    Raises
    ------
    synxray.datasets.lock.FolderBusy
        If another running build holds ``root``.
    """
    root = Path(root)
    state = check_output(root)
    if state == "complete":
        header = read_header(root)
        if header.get("config") != plan.config:
            raise ValueError(f"{str(root)!r} holds a finished dataset built with other settings; use a new folder")
        problems = verify_dataset(root, check_images=False)  # "complete" only once every file matches its sha256
        if problems:
            raise ValueError(
                f"{root} is a finished dataset, but {len(problems)} of its files do not match its manifest "
                f"(first: {problems[0]}); run 'synxray dataset verify {root}' for the list, then build into a "
                "new folder"
            )
        return {"state": "complete", "views": 0, "files": 0, "tasks_run": 0, "seconds": 0.0, "images_per_s": 0.0}
    if lock_held:
        return _build(plan, root, volumes, images_dir, workers, scheduler, scheduler_timeout, progress, log, on_task)
    created = not root.exists()
    try:
        with BuildLock(root / ".work" / "lock", log=log):
            return _build(
                plan, root, volumes, images_dir, workers, scheduler, scheduler_timeout, progress, log, on_task
            )
    except BaseException:
        discard_empty_work(root, created)
        raise


def discard_empty_work(root, created: bool = False) -> None:
    """After a failed run: remove ``root/.work`` when it holds no file but the plan (nothing to resume), and ``root``
    itself when this run created it and it is empty again, so a failure leaves no half-made folder.

    Work worth resuming (finished task parts, prepared volumes) is kept.
    """
    root = Path(root)
    work = root / ".work"
    try:
        keep = [p for p in work.rglob("*") if (p.is_file() or p.is_symlink()) and p != work / "plan.json"]
        if work.is_dir() and not keep:
            shutil.rmtree(work, ignore_errors=True)
        if created and root.is_dir() and not any(root.iterdir()):
            root.rmdir()
    except OSError:
        pass  # best effort: the failure being reported matters more


def part_problem(part: Path, task: dict, root: Path) -> str:
    """What is wrong with a finished task's part file, or ``""`` when it can be trusted.

    The part must be UTF-8 JSON lines, one record per planned record of ``task`` with the
    same files, and every file it names must exist under ``root`` with the sha256 it records.
    """
    try:
        lines = part.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        return f"byte {exc.start} is not UTF-8"
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    records = []
    for n, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line))
        except (ValueError, RecursionError) as exc:
            return f"line {n} is not valid JSON: {str(exc).splitlines()[0][:80]}"
    planned = task["records"]
    if len(records) != len(planned):
        return f"{len(records)} records where the task has {len(planned)}"
    for n, (rec, want) in enumerate(zip(records, planned), 1):
        if not isinstance(rec, dict) or rec.get("files") != want["files"] or not isinstance(rec.get("sha256"), dict):
            return f"line {n} is not this task's record"
        for key, rel in want["files"].items():
            path = root / rel
            if not path.is_file():
                return f"{rel} is missing"
            if sha256_file(path) != rec["sha256"].get(key):
                return f"{rel} does not match its recorded sha256"
    return ""


def _set_aside(part: Path, work: Path) -> Path:
    """Move a damaged part to ``work/damaged/`` under a name not taken yet; returns the new path."""
    aside = work / "damaged"
    aside.mkdir(parents=True, exist_ok=True)
    n = 0
    while (aside / f"{part.name}.{n}").exists():
        n += 1
    dest = aside / f"{part.name}.{n}"
    os.replace(part, dest)
    return dest


def _build(plan, root, volumes, images_dir, workers, scheduler, scheduler_timeout, progress, log, on_task):
    work = root / ".work"
    _check_plan_file(root, work / "plan.json", plan)
    swept = _sweep_tmp(root)
    parts = work / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    todo = _tasks_to_run(plan, root, work, parts, log)
    resumed = len(todo) < len(plan.tasks)
    if log and resumed:
        log(
            f"resuming: {len(plan.tasks) - len(todo)} of {len(plan.tasks)} tasks already done"
            + (f", {swept} temporary files removed" if swept else "")
        )
    ctx = _task_context(plan, root, volumes, images_dir)

    def n_views(t):
        return len(t.get("angles") or t.get("images"))

    total = sum(n_views(t) for t in todo)
    from synxray._shared.progress import Progress

    # a bar on a terminal, else a line every 2 s with the ETA (tasks finish up to a minute apart)
    bar = Progress(total, f"synxray dataset {plan.recipe}", "img", enabled=progress, file=sys.stderr)
    t0 = time.perf_counter()
    files = 0

    def on_done(task, records):
        nonlocal files
        body = "".join(dumps_record(r) + "\n" for r in records)
        write_bytes_atomic(parts / f"{task['id']}.jsonl", body.encode())
        files += len(task["files"])
        bar.update(n_views(task))
        if on_task is not None:
            on_task(time.perf_counter() - t0, n_views(task))

    try:
        _execute(todo, ctx, int(workers), scheduler, on_done, scheduler_timeout)
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    _write_manifest(plan, root, parts, volumes)
    shutil.rmtree(work, ignore_errors=True)
    return {
        "state": "resumed" if resumed else "built",
        "views": total,
        "files": files,
        "tasks_run": len(todo),
        "seconds": seconds,
        "images_per_s": total / seconds if seconds > 0 else 0.0,
    }


def _check_plan_file(root, plan_path, plan) -> None:
    """Refuse an unfinished build of other settings in ``root``; record this plan's config for a new one."""
    if plan_path.is_file():
        old = json.loads(plan_path.read_text())
        if old.get("config") != plan.config:
            raise ValueError(
                f"{str(root)!r} holds an unfinished build with other settings; rerun it with the same "
                "arguments or use a new folder"
            )
    else:
        write_json_atomic(plan_path, {"format": FORMAT, "config": plan.config, "tasks": len(plan.tasks)})


def _tasks_to_run(plan, root, work, parts, log) -> list:
    """The tasks whose part file is missing or damaged (a damaged one is moved aside, with a log line)."""
    todo = []
    for t in plan.tasks:
        part = parts / f"{t['id']}.jsonl"
        if not part.is_file():
            todo.append(t)
            continue
        why = part_problem(part, t, root)
        if why:
            dest = _set_aside(part, work)
            todo.append(t)
            if log:
                log(
                    f"{part.relative_to(root)} is damaged ({why}); moved to {dest.relative_to(root)}, "
                    f"its task runs again"
                )
    return todo


def _task_context(plan, root, volumes, images_dir) -> dict:
    """What every worker needs beside its task: the output root, the volumes and their hashes, the render settings."""
    ctx = {"root": str(root.resolve()), "image_size": plan.config["image_size"]}
    if volumes is not None:
        ctx.update(
            volumes=[v["path"] if os.path.isabs(v["path"]) else str(Path(v["path"]).resolve()) for v in volumes],
            volume_sha256=[v["sha256"] for v in volumes],
            backend=plan.config.get("backend", "warp"),
            device=plan.config.get("device", "cpu"),
            splat=plan.config.get("splat", "nearest"),
        )
        if plan.config.get("model") == "physics":
            if any("hu_sha256" not in v for v in volumes):
                raise ValueError(
                    "model 'physics' renders from HU: prepare the volumes with prepare_volumes(..., model='physics')"
                )
            ctx.update(
                model="physics",
                physics=plan.config["physics"],
                hu_volumes=[str(Path(v["hu_path"]).resolve()) for v in volumes],
                hu_sha256=[v["hu_sha256"] for v in volumes],
                pitch=[float(v["pitch_mm"]) for v in volumes],
            )
    if "crop_body" in plan.config:
        ctx["crop_body"] = {k: plan.config["crop_body"][k] for k in ("min_fraction", "level")}
    if images_dir is not None:
        ctx["images_dir"] = str(Path(images_dir).resolve())
    return ctx


def _write_manifest(plan, root, parts, volumes) -> None:
    """``manifest.jsonl`` from every task's part file (sorted records) and ``dataset.json`` with its sha256."""
    records = []
    for t in plan.tasks:
        for line in (parts / f"{t['id']}.jsonl").read_text().splitlines():
            records.append(json.loads(line))
    records.sort(key=_sort_key)
    body = "".join(dumps_record(r) + "\n" for r in records).encode()
    write_bytes_atomic(root / "manifest.jsonl", body)
    counts = plan.counts()
    header = {
        "format": FORMAT,
        "recipe": plan.recipe,
        "config": plan.config,
        "counts": counts,
        "manifest_sha256": sha256_bytes(body),
        "sources": _header_sources(plan, volumes),
    }
    write_json_atomic(root / "dataset.json", header)


def _header_sources(plan, volumes):
    if volumes is None:
        return plan.sources
    out = []
    for src, v in zip(plan.sources, volumes):
        d = dict(src, shape=v["shape"], spacing=v["spacing"], fitted_shape=v["fitted_shape"], fitted_sha256=v["sha256"])
        if "hu_sha256" in v and plan.config.get("model") == "physics":
            d.update(fitted_hu_sha256=v["hu_sha256"], pitch_mm=v["pitch_mm"])
        out.append(d)
    return out
