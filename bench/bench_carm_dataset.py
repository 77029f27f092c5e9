"""C-arm training data throughput: the ``carm`` recipe, :class:`OnlineCarm`, and online views in SR training.

Run (prints Markdown tables, the numbers in ``bench/RESULTS.md``; ``--json PATH`` writes them too)::

    nice -n 10 python bench/bench_carm_dataset.py --json out/bench_carm_dataset.json

What is timed, on the native example chest CT (``synxray fetch-example chest-ct-dicom``) at a 256 x 256
detector unless ``--ct`` / ``--size`` say otherwise:

1. **The recipe**: :func:`synxray.datasets.build` of a :func:`~synxray.datasets.carm_plan.plan_carm` plan per
   model (``attenuation``, ``lut``, ``physics``), on 1 and 2 local worker processes and on a Dask
   ``LocalCluster`` of 2 single-threaded worker processes.  A view is its image plus one mask and line-length
   render per material (4) and its files.  *wall*: views over the whole build (worker start-up, CT load and
   the resident projectors included); *steady*: with ``W`` workers, the views of the tasks finished after
   the ``W``-th over the time from the ``W``-th to the last (every worker started: the rate that scales to
   a large dataset).
2. **Online views**: :class:`synxray.datasets.OnlineCarm` in this process, the image only (no masks), batches
   of ``--batch`` poses in one sweep, the first (projector build) excluded.
3. **SR training from online views**: ``sr train`` with ``data.source=online`` (the default TTSR config:
   batch 4, 64 x 64 crops of 128 x 128 views, two views rendered per sample) for ``--sr-steps`` steps; the
   share of the training step time (batch assembly included) spent inside ``OnlineCarm.render``.

Every row records the load average and hypervisor steal (``bench/machine.py``) of its timed region.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine  # noqa: E402

MODELS = ("attenuation", "lut", "physics")


def _ct() -> str:
    from synxray.ct.examples import fetch_example

    return str(fetch_example("chest-ct-dicom"))


def _cpu() -> float:
    return sum(
        r.ru_utime + r.ru_stime
        for r in (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    )


def _drop_caches() -> None:
    """Free the recipe's per-process projectors: a 1-worker build runs in this process and keeps them
    (about 5 GB for the native chest CT), which the 2-worker runs beside it would double."""
    import gc

    from synxray.datasets import carm_plan

    with carm_plan._CACHE_LOCK:
        carm_plan._CACHE.clear()
    gc.collect()


def recipe(ct: str, model: str, views: int, size: int, out: Path, workers: int, scheduler=None, masks=True) -> dict:
    """Build ``views`` views of the recipe; the wall and steady rates (module docstring)."""
    from synxray.datasets import build, plan_carm

    plan = plan_carm([ct], views, 0, detector_shape=(size, size), model=model, block=2, masks=masks)
    marks = []
    snap, c0, t0 = machine.snapshot(), _cpu(), time.perf_counter()
    build(plan, out, workers=workers, scheduler=scheduler, progress=False, on_task=lambda t, n: marks.append((t, n)))
    dt = time.perf_counter() - t0
    info = machine.since(snap)
    _drop_caches()
    marks.sort()
    # steady: from the moment every worker has finished a task (all started) to the last task
    k = min(workers, len(marks) - 1)
    steady = sum(n for _, n in marks[k:]) / (marks[-1][0] - marks[k - 1][0]) if len(marks) > k >= 1 else float("nan")
    return {
        "model": model,
        "how": "LocalCluster(2)" if scheduler else f"{workers} worker(s)",
        "views": views,
        "seconds": dt,
        "wall": views / dt,
        "steady": steady,
        "first_task_s": marks[0][0] if marks else float("nan"),
        "task_done_s": [round(t, 2) for t, _ in marks],
        # children's CPU counts only once they exit (local workers); a Dask cluster's workers are not children
        "cpu_per_view": (_cpu() - c0) / views if not scheduler else float("nan"),
    } | info


def online(ct: str, model: str, views: int, size: int, batch: int) -> dict:
    """:class:`OnlineCarm` views/s in this process (the image only), after a first batch that builds the projector."""
    from synxray.datasets import OnlineCarm

    ds = OnlineCarm([ct], 0, views + batch, batch=batch, model=model, detector_shape=(size, size))
    t0 = time.perf_counter()
    ds.render(range(batch))
    first = time.perf_counter() - t0
    snap, t0 = machine.snapshot(), time.perf_counter()
    for s in range(batch, views + batch, batch):
        ds.render(range(s, min(s + batch, views + batch)))
    dt = time.perf_counter() - t0
    del ds
    _drop_caches()
    row = {"model": model, "views": views, "batch": batch, "first_s": first, "seconds": dt, "rate": views / dt}
    return row | machine.since(snap)


def sr_wait(ct: str, steps: int, out: Path) -> dict:
    """The share of ``steps`` default-config TTSR steps spent rendering online views."""
    from synxray.datasets.carm_online import OnlineCarm
    from synxray.sr.config import validate
    from synxray.sr.train import Trainer

    cfg = validate(
        {
            "name": "bench_online",
            "device": "cpu",
            "data": {"source": "online", "online": {"ct": ct}, "n_train": 4 * steps, "n_val": 1, "cache_dir": None},
            "train": {"epochs": 1, "max_steps": steps, "progress": False, "out_dir": str(out), "val_every": 1000},
        }
    )
    spent = [0.0]
    render = OnlineCarm.render

    def timed(self, *a, **kw):
        t0 = time.perf_counter()
        try:
            return render(self, *a, **kw)
        finally:
            spent[0] += time.perf_counter() - t0

    tr = Trainer(cfg)  # builds the projector and the validation views
    tr.train_set.online.render([0, 1])  # warm: kernels, the level, the chords
    OnlineCarm.render = timed
    try:
        snap = machine.snapshot()
        tr.fit()
    finally:
        OnlineCarm.render = render
    d = cfg["data"]
    return {
        "steps": tr.step,
        "batch": cfg["train"]["batch_size"],
        "crop": d["crop"],
        "view": d["volume_size"] if d["image_size"] is None else d["image_size"],
        "step_s": tr.elapsed / max(1, tr.step),
        "render_s": spent[0] / max(1, tr.step),
        "fraction": spent[0] / tr.elapsed,
        "threads": os.cpu_count(),
    } | machine.since(snap)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ct", default=None, help="CT source (default: the native example chest CT)")
    ap.add_argument("--size", type=int, default=256, help="detector side (default 256)")
    ap.add_argument("--models", default=",".join(MODELS), help="comma-separated models (default all three)")
    ap.add_argument("--views", default="attenuation=16,lut=8,physics=12", help="recipe views per model")
    ap.add_argument("--online-views", type=int, default=16, help="OnlineCarm views per model (default 16)")
    ap.add_argument("--batch", type=int, default=4, help="OnlineCarm poses per sweep (default 4)")
    ap.add_argument("--sr-steps", type=int, default=3, help="SR training steps (0: skip; default 3)")
    ap.add_argument("--skip-recipe", action="store_true", help="only the online measurements")
    ap.add_argument("--no-masks", action="store_true", help="recipe views without masks (one render a view)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = ap.parse_args()
    ct = a.ct or _ct()
    counts = {k: int(v) for k, v in (p.split("=") for p in a.views.split(","))}
    models = [m for m in a.models.split(",") if m]
    res = {"ct": ct, "size": a.size, "cpus": os.cpu_count(), "recipe": [], "online": [], "sr": None}
    tmp = Path(tempfile.mkdtemp(prefix="bench_carm_dataset_"))
    try:
        if not a.skip_recipe:
            from distributed import LocalCluster

            for m in models:
                for w in (1, 2):
                    r = recipe(ct, m, counts[m], a.size, tmp / f"{m}_{w}", w, masks=not a.no_masks)
                    res["recipe"].append(r)
                    print(json.dumps(r), flush=True)
                with LocalCluster(
                    n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
                ) as cluster:
                    r = recipe(
                        ct, m, counts[m], a.size, tmp / f"{m}_dask", 2, cluster.scheduler_address, not a.no_masks
                    )
                res["recipe"].append(r)
                print(json.dumps(r), flush=True)
        for m in models:
            r = online(ct, m, a.online_views, a.size, a.batch)
            res["online"].append(r)
            print(json.dumps(r), flush=True)
        if a.sr_steps:
            res["sr"] = sr_wait(ct, a.sr_steps, tmp / "sr")
            print(json.dumps(res["sr"]), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    load = lambda r: f"{r['loadavg_before'][0]:.1f}-{r['loadavg_after'][0]:.1f}"  # noqa: E731
    steal = lambda r: f"{r.get('steal_pct', float('nan')):.0f}"  # noqa: E731
    if res["recipe"]:
        print(f"\nRecipe, {a.size}^2, {Path(ct).name} (views/s; a view = image + 4 material masks and their files)\n")
        print(
            "| model | run on | views | time (s) | views/s wall | views/s steady | first task (s) | CPU s/view | load | steal % |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in res["recipe"]:
            print(
                f"| {r['model']} | {r['how']} | {r['views']} | {r['seconds']:.1f} | {r['wall']:.3f} | {r['steady']:.3f} "
                f"| {r['first_task_s']:.1f} | {r['cpu_per_view']:.2f} | {load(r)} | {steal(r)} |"
            )
    print(f"\nOnlineCarm, {a.size}^2, image only, one process, {a.batch} poses per sweep\n")
    print("| model | views | first batch (s) | views/s | load | steal % |")
    print("|---|---|---|---|---|---|")
    for r in res["online"]:
        print(f"| {r['model']} | {r['views']} | {r['first_s']:.1f} | {r['rate']:.2f} | {load(r)} | {steal(r)} |")
    if res["sr"]:
        s = res["sr"]
        print(
            f"\nSR (default TTSR config, batch {s['batch']}, {s['crop']}^2 crops of {s['view']}^2 online views): "
            f"{s['steps']} steps of {s['step_s']:.2f} s, {s['render_s']:.2f} s of each rendering: "
            f"{100 * s['fraction']:.0f} % of the step (load {load(s)}, steal {steal(s)} %)"
        )


if __name__ == "__main__":
    main()
