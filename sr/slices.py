"""Full-scale training in time slices: each slice a fresh process that resumes exactly from ``last.pt``.

For an accelerator lent in short windows (or a job queue with a wall limit):
every slice runs ``synxray sr train CONFIG ... train.resume=auto
train.time_limit_s=SLICE`` in a new process, which stops after ``SLICE``
seconds at a step boundary, writes ``last.pt`` (model, optimizers, RNG states:
the uninterrupted run is repeated bit for bit) and exits; the next slice
continues.  After each slice the checkpoint size is checked against
``--max-mb`` (what can be carried between slices).  ``best.pt`` holds weights
only (``train.best_fp16`` halves them), so nothing is stored twice.

Run (thesis scale, on ``cuda`` when present)::

    python -m synxray.sr.slices sr/configs/full_ttsr_fd.yaml --slice-s 480 --max-mb 60
    python -m synxray.sr.slices sr/configs/full_ttsr_fd.yaml --slices 1     # one slice per call (a job each)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

__all__ = ["run_slices", "subprocess_runner", "checkpoint_mb", "main"]


def checkpoint_mb(config, overrides=()) -> dict:
    """Size in MB (10^6 bytes) of the ``last.pt`` a config's training writes, without training or data.

    Builds the networks and optimizers, gives every parameter a zero gradient and
    takes one optimizer step (so Adam's moments exist, as after any real step),
    then serialises :meth:`Trainer.state` in memory.
    """
    import io

    import torch

    from synxray.sr.config import load_config
    from synxray.sr.train import Trainer

    cfg = load_config(config, [*overrides, "train.resume=null"])
    tr = Trainer(cfg, {"train": [None], "val": None})
    for opt in (tr.opt_g, tr.opt_d):
        if opt is not None:
            for g in opt.param_groups:
                for p in g["params"]:
                    p.grad = torch.zeros_like(p)
            opt.step()
    buf = io.BytesIO()
    torch.save(tr.state(), buf)
    n_g = sum(p.numel() for p in tr.gen_params)
    n_d = sum(p.numel() for p in tr.critic.parameters()) if tr.critic is not None else 0
    return {"last_pt_mb": buf.tell() / 1e6, "generator_params": n_g, "critic_params": n_d}


def subprocess_runner(config, overrides) -> dict:
    """Run one slice as ``python -m synxray.cli sr train`` in a new process; returns its summary."""
    cmd = [sys.executable, "-m", "synxray.cli", "sr", "train", str(config), *overrides]
    done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"slice failed with exit code {done.returncode}: {' '.join(cmd)}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_slices(config, overrides=(), slice_s: float = 480.0, max_mb: float = 60.0, slices: int | None = None,
               runner=subprocess_runner, log=print) -> dict:
    """Run slices until the training finishes (or ``slices`` slices ran); returns the last summary.

    Raises
    ------
    ValueError
        If a slice leaves a ``last.pt`` larger than ``max_mb`` (MB = 10^6 bytes).
    """
    from synxray.sr.config import load_config

    out = Path(load_config(config, overrides)["train"]["out_dir"])
    n, summary = 0, None
    while slices is None or n < slices:
        summary = runner(config, [*overrides, "train.resume=auto", f"train.time_limit_s={float(slice_s)}"])
        n += 1
        mb = (out / "last.pt").stat().st_size / 1e6
        log(f"slice {n}: step {summary['step']} epoch {summary['epoch']}, last.pt {mb:.1f} MB"
            + (", finished" if summary["finished"] else ""))
        if mb > max_mb:
            raise ValueError(f"{out / 'last.pt'} is {mb:.1f} MB, above --max-mb {max_mb:g}: use smaller networks "
                             "or carry a larger checkpoint (exact resume needs float32 weights and Adam moments)")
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
    p.add_argument("--checkpoint-size", action="store_true", help="only print the size of last.pt for this config")
    a = p.parse_args(argv)
    if a.checkpoint_size:
        print(json.dumps(checkpoint_mb(a.config, a.overrides)))
        return 0
    try:
        s = run_slices(a.config, a.overrides, a.slice_s, a.max_mb, a.slices)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"slices: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
