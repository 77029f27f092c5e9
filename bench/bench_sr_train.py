"""Training speed of the CPU SR configuration: steps/s, GFLOP/s, and where a step's time goes.

Run the full measurement (prints Markdown, the numbers in ``sr/RESULTS.md`` section 4)::

    nice -n 10 python bench/bench_sr_train.py --config sr/configs/cpu_ttsr.yaml --steps 20

or the pytest-benchmark form (one generator step of the CPU TTSR configuration)::

    python -m pytest bench/bench_sr_train.py --benchmark-columns=median,rounds

What is timed, per training step of :class:`synxray.sr.train.Trainer` (batch 4):

- *data*: building the batch (dataset items and collation) from the in-memory views;
- *LTE*: the texture extractor's forward passes (LR_sr, Ref_sr, Ref), by forward hooks;
- *search*: relevance search and texture transfer (:func:`synxray.sr.archs.search_transfer`), forward;
- *VGG*: the perceptual loss's VGG19 forward, when the config has one;
- the rest (backbone forward, every backward, the optimizer) is the step minus these.
  Backward time is not split by module.

GFLOP/s counts the floating-point operations of one step (forward and backward,
``torch.utils.flop_counter.FlopCounterMode``) over its median wall time.  Also
timed: one training sample read from a ``synxray dataset`` folder (two PNG
patches, then LR and Ref_sr made) against one rendered on the fly from a
resident :class:`synxray.Projector` (two views, then crop and degrade), at the
CPU configuration's 128 x 128 views and 48 x 48 crops.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

import synxray.sr.archs as archs
from synxray.sr.config import load_config
from synxray.sr.train import Trainer


class _Timer:
    def __init__(self):
        self.t = {"data": 0.0, "LTE": 0.0, "search": 0.0, "VGG": 0.0}

    def hook_module(self, module, key):
        start = {}
        module.register_forward_pre_hook(lambda m, a: start.__setitem__("t", time.perf_counter()))
        module.register_forward_hook(
            lambda m, a, o: self.t.__setitem__(key, self.t[key] + time.perf_counter() - start["t"])
        )


def _trainer(config, overrides):
    cfg = load_config(
        config,
        [
            *overrides,
            "train.progress=false",
            "train.val_progress=false",
            f"train.out_dir={tempfile.mkdtemp(prefix='sr_speed_')}",
        ],
    )
    return Trainer(cfg), cfg


def measure(config, steps=20, overrides=()) -> dict:
    tr, cfg = _trainer(config, overrides)
    timer = _Timer()
    if hasattr(tr.net, "lte"):
        timer.hook_module(tr.net.lte, "LTE")
    for l in tr.losses:
        if hasattr(l, "vgg"):
            timer.hook_module(l.vgg, "VGG")
    orig = archs.search_transfer

    def timed_search(*a, **k):
        t0 = time.perf_counter()
        try:
            return orig(*a, **k)
        finally:
            timer.t["search"] += time.perf_counter() - t0

    archs.search_transfer = timed_search
    try:
        bs, n = cfg["train"]["batch_size"], len(tr.train_set)
        epoch = cfg["train"]["warmup_epochs"]  # past the warm-up: every loss active

        def batch(i):
            t0 = time.perf_counter()
            b = tr._to_device(default_collate([tr.train_set[(i * bs + j) % n] for j in range(bs)]))
            timer.t["data"] += time.perf_counter() - t0
            return b

        tr.train_step(batch(0), epoch)  # warm-up (lazy initialisation)
        from torch.utils.flop_counter import FlopCounterMode

        b = batch(1)
        with FlopCounterMode(display=False) as fc:
            tr.train_step(b, epoch)
        flops = fc.get_total_flops()
        timer.t = dict.fromkeys(timer.t, 0.0)
        walls = []
        for i in range(steps):
            t0 = time.perf_counter()
            tr.train_step(batch(i + 2), epoch)
            walls.append(time.perf_counter() - t0)
    finally:
        archs.search_transfer = orig
    total = sum(walls)
    shares = {k: v / total for k, v in timer.t.items()}
    med = statistics.median(walls)
    return {
        "steps": steps,
        "median_step_s": med,
        "steps_per_s": 1.0 / med,
        "gflop_per_step": flops / 1e9,
        "gflop_per_s": flops / 1e9 / med,
        "shares": shares,
        "threads": torch.get_num_threads(),
        "params": sum(p.numel() for p in tr.net.parameters()),
    }


def step_case(config, overrides=(), past_warmup=True):
    """A :class:`Trainer` from ``config`` (with ``overrides``) and a call that runs one training step.

    The call alternates between two batches made here (data loading is outside it);
    ``past_warmup``: at the first epoch after the warm-up, where every loss of the
    config is active, else at epoch 0.  Returns ``(trainer, cfg, call)``.
    """
    tr, cfg = _trainer(config, overrides)
    bs, n = cfg["train"]["batch_size"], len(tr.train_set)
    batches = [tr._to_device(default_collate([tr.train_set[(i * bs + j) % n] for j in range(bs)])) for i in range(2)]
    epoch = cfg["train"]["warmup_epochs"] if past_warmup else 0
    state = {"i": 0}

    def step():
        tr.train_step(batches[state["i"] % 2], epoch)
        state["i"] += 1

    return tr, cfg, step


def sample_sources(n=10, size=128, crop=48) -> dict:
    """Seconds per training sample: PNG patches from a dataset folder vs rendered from a resident projector."""
    import synxray
    from synxray.cli import main
    from synxray.datasets import SynXrayRefSR
    from synxray.sr.data import make_sample

    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "ds"
        assert (
            main(
                [
                    "dataset",
                    "refsr",
                    "--ct",
                    f"phantom:{size}",
                    "--patient",
                    "a",
                    "--image-size",
                    str(size),
                    "--crop-size",
                    str(crop),
                    "--limit",
                    "2",
                    "--test-groups",
                    "0",
                    "--quiet",
                    "--workers",
                    "1",
                    "--backend",
                    "numba",
                    "-o",
                    str(root),
                ]
            )
            == 0
        )
        ds = SynXrayRefSR(root, "train", kernel="pil_bicubic")
        ds[0]
        t0 = time.perf_counter()
        for i in range(n):
            ds[i % len(ds)]
        png = (time.perf_counter() - t0) / n
    vol = synxray.head_phantom(size)
    proj = synxray.Projector(vol, backend="numba", detector_shape=(size, size))
    rng = np.random.default_rng(0)

    def rendered(i):
        tx, ty = 24.0 * (i % 15 - 7), 24.0 * (i // 15 % 15 - 7)
        views = proj.sweep([(tx, ty), (tx + rng.uniform(-45, 45), ty + rng.uniform(-45, 45))]).cpu().numpy()
        v = (255 - np.rint(np.clip(views, 0, 255))).astype(np.uint8)
        y, x = rng.integers(0, size - crop + 1, 2)
        return make_sample(v[0, y : y + crop, x : x + crop], v[1, y : y + crop, x : x + crop])

    rendered(0)
    t0 = time.perf_counter()
    for i in range(n):
        rendered(i)
    return {"png_s": png, "rendered_s": (time.perf_counter() - t0) / n}


def test_sr_train_step_cpu_ttsr(benchmark):
    _, _, step = step_case(
        "sr/configs/cpu_ttsr.yaml", ["data.source=phantom", "data.n_train=4", "data.cache_dir=null"], past_warmup=False
    )
    step()
    benchmark.pedantic(step, rounds=5, iterations=1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="sr/configs/cpu_ttsr.yaml")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--samples", type=int, default=10)
    a = p.parse_args(argv)
    import os

    r = measure(a.config, a.steps, a.overrides)
    s = sample_sources(a.samples)
    print(
        f"config {a.config} {' '.join(a.overrides)}; {r['params'] / 1e6:.2f} M parameters; torch threads {r['threads']}; "
        f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    print("")
    print(
        "| steps | median s/step | steps/s | GFLOP/step | GFLOP/s | data | LTE (fwd) | search (fwd) | VGG (fwd) | rest |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    sh = r["shares"]
    rest = 1.0 - sum(sh.values())
    print(
        f"| {r['steps']} | {r['median_step_s']:.3f} | {r['steps_per_s']:.2f} | {r['gflop_per_step']:.2f} | "
        f"{r['gflop_per_s']:.2f} | {sh['data']:.1%} | {sh['LTE']:.1%} | {sh['search']:.1%} | {sh['VGG']:.1%} | {rest:.1%} |"
    )
    print("")
    print(
        f"one training sample: PNG patches {s['png_s'] * 1e3:.1f} ms, rendered from a resident projector "
        f"{s['rendered_s'] * 1e3:.1f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
