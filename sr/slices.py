"""Full-scale training in time slices: each slice a fresh process that resumes from ``last.pt``.

For an accelerator lent in short windows (or a job queue with a wall limit):
every slice runs ``synxray sr train CONFIG ... train.resume=auto
train.time_limit_s=SLICE`` in a new process, which stops after ``SLICE``
seconds at a step boundary, writes ``last.pt`` (model, optimizers, RNG states)
and exits; the next slice continues.  ``best.pt`` holds weights only
(``train.best_fp16`` halves them), so nothing is stored twice.

``last.pt`` must stay under ``--max-mb`` (what can be carried between slices).
``--precision`` picks ``train.checkpoint_precision`` (:func:`synxray.sr.train.pack_state`):

- ``fp32``: exact; the sliced run repeats the uninterrupted one bit for bit.
  12 bytes per generator parameter (weight, Adam ``exp_avg``, ``exp_avg_sq``),
  8 per critic parameter (its Adam ``beta1 = 0`` makes ``exp_avg`` rebuildable).
- ``fp16``: float16 weights, bfloat16 Adam moments: 6 and 4 bytes per parameter;
  each resume rounds the state once, so the continuation is close to, not equal
  to, the uninterrupted run.
- ``auto`` (default): ``fp32`` when its ``last.pt`` fits under ``--max-mb``, else
  ``fp16`` when that fits (logged as approximate), else an error before training.

Run (thesis scale, on ``cuda`` when present)::

    python -m synxray.sr.slices sr/configs/full_ttsr_fd.yaml --slice-s 480 --max-mb 60
    python -m synxray.sr.slices sr/configs/full_ttsr_fd.yaml --slices 1     # one slice per call (a job each)
    python -m synxray.sr.slices sr/configs/full_ttsr_fd.yaml --checkpoint-size  # sizes per tensor group only
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

__all__ = ["run_slices", "subprocess_runner", "checkpoint_mb", "choose_precision", "main"]


def _group(key, opt_groups) -> str:
    """The tensor group a checkpoint index key belongs to (rows of ``--checkpoint-size``)."""
    sect = key[0]
    if sect == "model":
        return "generator weights: LTE" if key[1].startswith("lte.") else "generator weights: main"
    if sect == "aux":
        return "loss-module weights (dual model)"
    if sect == "critic":
        return "critic weights"
    who = "generator" if sect == "opt_g" else "critic"
    if key[2] == "step":
        return "Adam step counters"
    grp = opt_groups[sect].get(key[1], "main")
    label = f"{who} Adam {key[2]}" + (f": {grp}" if who == "generator" else "")
    return label


def checkpoint_mb(config, overrides=(), precision: str | None = None) -> dict:
    """Sizes in MB (10^6 bytes) of the ``last.pt`` a config's training writes, without training or data.

    Builds the networks and optimizers on the CPU, gives every parameter a zero
    gradient and takes one optimizer step (so Adam's moments exist, as after any
    real step), then serialises :meth:`Trainer.state` in memory: in layout version 1
    (the plain state dict earlier releases wrote) and in layout 2 at each precision.

    Returns
    -------
    dict
        ``last_pt_mb`` (at ``precision``, default the config's
        ``train.checkpoint_precision``), ``precision``, ``mb`` (per precision and
        ``v1``), ``groups`` (MB per tensor group and layout, from the stored
        index: what each part of the file costs), ``generator_params``,
        ``critic_params``.
    """
    import io

    import torch

    from synxray.sr.config import load_config
    from synxray.sr.train import PRECISIONS, Trainer, pack_state

    # on the CPU: sizes do not depend on the device, and the slices need the accelerator's memory
    cfg = load_config(config, [*overrides, "train.resume=null", "device=cpu"])
    prec = precision or cfg["train"].get("checkpoint_precision", "fp32")
    tr = Trainer(cfg, {"train": [None], "val": None})
    for opt in (tr.opt_g, tr.opt_d):
        if opt is not None:
            for g in opt.param_groups:
                for p in g["params"]:
                    p.grad = torch.zeros_like(p)
            opt.step()
    st = tr.state()

    def size(obj) -> float:
        buf = io.BytesIO()
        torch.save(obj, buf)
        return buf.tell() / 1e6

    mb, groups = {"v1": size(st)}, {}
    opt_groups = {
        n: {pid: g.get("name", "main") for g in sd["param_groups"] for pid in g["params"]}
        for n, sd in (("opt_g", st["opt_g"]), ("opt_d", st["opt_d"]))
        if sd is not None
    }
    for p in PRECISIONS:
        ck = pack_state(st, p)
        mb[p] = size(ck)
        for key, shape, dtype, stored, _ in ck["index"]:
            n = 1
            for d in shape:
                n *= d
            row = groups.setdefault(_group(key, opt_groups), {"v1": 0.0, **{q: 0.0 for q in PRECISIONS}})
            per = {"signbit": 1 / 8, "zeros": 0.0}  # bytes per element of the rebuilt exp_avg
            row[p] += n * (per[stored] if stored in per else getattr(torch, stored).itemsize) / 1e6
            if p == PRECISIONS[0]:
                row["v1"] += n * getattr(torch, dtype).itemsize / 1e6
    rng = size(st["rng"])
    groups["RNG states"] = {k: rng for k in ("v1", *PRECISIONS)}
    for k in ("v1", *PRECISIONS):
        groups.setdefault("config, index, file overhead", {})[k] = mb[k] - sum(
            r[k] for n, r in groups.items() if n != "config, index, file overhead"
        )
    n_g = sum(p.numel() for p in tr.gen_params)
    n_d = sum(p.numel() for p in tr.critic.parameters()) if tr.critic is not None else 0
    return {
        "last_pt_mb": mb[prec],
        "precision": prec,
        "mb": mb,
        "groups": groups,
        "generator_params": n_g,
        "critic_params": n_d,
    }


def choose_precision(
    config, overrides=(), max_mb: float = 60.0, precision: str = "auto", sizes=None
) -> tuple[str, dict]:
    """``(precision, sizes)`` for a sliced run: ``auto`` picks ``fp32`` if it fits ``max_mb``, else ``fp16``.

    Raises
    ------
    ValueError
        If the chosen (or every) precision's ``last.pt`` exceeds ``max_mb``, or ``precision``
        is not ``auto``, ``fp32`` or ``fp16``.
    """
    from synxray.sr.train import PRECISIONS

    if precision not in ("auto", *PRECISIONS):
        raise ValueError(f"--precision must be auto, {' or '.join(PRECISIONS)}, got {precision!r}")
    sizes = sizes if sizes is not None else checkpoint_mb(config, overrides)
    mb = sizes["mb"]
    fits = [p for p in PRECISIONS if mb[p] <= max_mb]
    pick = precision if precision != "auto" else (fits[0] if fits else None)
    if pick is None or mb[pick] > max_mb:
        got = ", ".join(f"{p} {mb[p]:.1f} MB" for p in PRECISIONS)
        raise ValueError(
            f"last.pt would be above --max-mb {max_mb:g} ({got}): use smaller networks or carry a larger checkpoint"
        )
    return pick, sizes


def subprocess_runner(config, overrides) -> dict:
    """Run one slice as ``python -m synxray.cli sr train`` in a new process; returns its summary."""
    cmd = [sys.executable, "-m", "synxray.cli", "sr", "train", str(config), *overrides]
    done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"slice failed with exit code {done.returncode}: {' '.join(cmd)}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_slices(
    config,
    overrides=(),
    slice_s: float = 480.0,
    max_mb: float = 60.0,
    slices: int | None = None,
    runner=subprocess_runner,
    log=print,
    precision: str | None = None,
) -> dict:
    """Run slices until the training finishes (or ``slices`` slices ran); returns the last summary.

    Parameters
    ----------
    precision : {None, "auto", "fp32", "fp16"}
        ``None``: the config's ``train.checkpoint_precision``, nothing checked before the
        first slice; otherwise chosen by :func:`choose_precision` (sizes computed before
        any training) and passed to every slice as ``train.checkpoint_precision``.

    Raises
    ------
    ValueError
        If ``last.pt`` is (or would be) larger than ``max_mb`` (MB = 10^6 bytes).
    """
    from synxray.sr.config import load_config

    cfg = load_config(config, overrides)
    out = Path(cfg["train"]["out_dir"])
    extra = []
    if precision is not None:
        pick, sizes = choose_precision(config, overrides, max_mb, precision)
        exact = (
            "exact resume"
            if pick == "fp32"
            else (f"APPROXIMATE resume: the fp32 last.pt ({sizes['mb']['fp32']:.1f} MB) is above --max-mb {max_mb:g}")
        )
        log(f"checkpoint precision {pick}: last.pt {sizes['mb'][pick]:.1f} MB ({exact})")
        if pick != cfg["train"].get("checkpoint_precision", "fp32"):
            extra = [f"train.checkpoint_precision={pick}"]
    n, summary = 0, None
    while slices is None or n < slices:
        summary = runner(config, [*overrides, *extra, "train.resume=auto", f"train.time_limit_s={float(slice_s)}"])
        n += 1
        mb = (out / "last.pt").stat().st_size / 1e6
        log(
            f"slice {n}: step {summary['step']} epoch {summary['epoch']}, last.pt {mb:.1f} MB"
            + (", finished" if summary["finished"] else "")
        )
        if mb > max_mb:
            raise ValueError(
                f"{out / 'last.pt'} is {mb:.1f} MB, above --max-mb {max_mb:g}: use smaller networks, "
                "--precision fp16 (approximate resume) or carry a larger checkpoint"
            )
        if summary["finished"]:
            break
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m synxray.sr.slices", description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. train.epochs=100")
    p.add_argument("--slice-s", type=float, default=480.0, help="seconds per slice (default 480: 8 minutes)")
    p.add_argument("--max-mb", type=float, default=60.0, help="largest last.pt carried between slices (MB)")
    p.add_argument("--slices", type=int, default=None, help="stop after this many slices (default: until finished)")
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "fp16"),
        default="auto",
        help="last.pt precision: fp32 exact, fp16 approximate; auto: fp32 if it fits --max-mb (default)",
    )
    p.add_argument(
        "--checkpoint-size",
        action="store_true",
        help="only print the sizes of last.pt for this config (JSON: per precision and tensor group)",
    )
    a = p.parse_args(argv)
    try:
        if a.checkpoint_size:
            print(json.dumps(checkpoint_mb(a.config, a.overrides)))
            return 0
        s = run_slices(a.config, a.overrides, a.slice_s, a.max_mb, a.slices, precision=a.precision)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"slices: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
