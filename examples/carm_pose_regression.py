"""Train a small CNN to read the C-arm angles off a view, on views rendered while it trains.

Each step renders a fresh batch of C-arm views of a CT with :class:`synxray.datasets.OnlineCarm` (the
``carm`` recipe's poses: primary in [-40, 40] deg, secondary in [-20, 20] deg, SID, SDD and a 10 mm
isocentre jitter drawn per view) and regresses ``(primary / 40, secondary / 20)`` from the line
integral image with a mean squared error.  It prints the loss as it falls, then the mean absolute
angle error (degrees) on views of another seed that training never drew.  An example of the loop,
not a benchmark::

    python examples/carm_pose_regression.py              # the example chest CT at 64 voxels, 64^2 detector
    python examples/carm_pose_regression.py --ct phantom:64 --steps 100

The default CT is the example chest CT (``synxray fetch-example chest-ct-dicom``) block-averaged to
about 64 voxels per axis (:func:`synxray.sr.data.load_volume`), written once to
``out/carm_pose_regression/chest64.npy`` (gray, 1 mm voxels).  The head phantom is nearly symmetric
under the primary rotation, so its angles are hard to read (the loss stays near the 1/3 of guessing the
mean).  Each step's views are new, so the falling loss is a generalisation loss as well.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from synxray.datasets import OnlineCarm

SCALE = torch.tensor([40.0, 20.0])  # the half-widths of the default primary and secondary ranges (deg)


def network(size: int) -> nn.Module:
    """Four stride-2 convolutions and a linear head over the whole (size / 16)^2 map: (B, 1, S, S) -> (B, 2).

    The head sees where the features lie (no global pooling): a view at primary ``+a`` is close to the
    mirror image of the view at ``-a``, so the sign of the angle is in the layout.
    """

    def block(i, o):
        return nn.Sequential(nn.Conv2d(i, o, 3, stride=2, padding=1), nn.BatchNorm2d(o), nn.ReLU())

    side = size // 16
    return nn.Sequential(block(1, 16), block(16, 32), block(32, 32), block(32, 32), nn.Flatten(),
                         nn.Linear(32 * side * side, 2))  # fmt: skip


def inputs(batch) -> torch.Tensor:
    """The line integral ``-log(t)`` of the view: the network's input."""
    return batch["integral"].float()


def chest64() -> str:
    """The example chest CT block-averaged to about 64 voxels per axis, as a gray ``.npy`` (made once)."""
    path = Path("out/carm_pose_regression/chest64.npy")
    if not path.is_file():
        from synxray.sr.data import load_volume

        vol, _ = load_volume("chest_ct", 64)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, vol, allow_pickle=False)
    return str(path)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ct", default="chest64", help="CT source (default chest64: the chest CT at 64 voxels)")
    ap.add_argument("--size", type=int, default=64, help="detector side in pixels (default 64)")
    ap.add_argument("--steps", type=int, default=300, help="training steps (default 300)")
    ap.add_argument("--batch", type=int, default=16, help="views per step, one sweep (default 16)")
    ap.add_argument("--workers", type=int, default=0, help="DataLoader workers rendering views (default 0)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the poses and the network (default 0)")
    a = ap.parse_args(argv)
    if a.ct == "chest64":
        a.ct = chest64()
    torch.manual_seed(a.seed)
    common = dict(detector_shape=(a.size, a.size), batch=a.batch, workers=max(1, a.workers))
    train = OnlineCarm([a.ct], a.seed, a.steps * a.batch, **common)
    held_out = OnlineCarm([a.ct], a.seed + 1, 4 * a.batch, **common)
    net = network(a.size)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses, t0, wait = [], time.perf_counter(), 0.0
    t_load = time.perf_counter()
    for step, batch in enumerate(DataLoader(train, batch_size=None, num_workers=a.workers), 1):
        wait += time.perf_counter() - t_load
        target = batch["pose"][:, :2] / SCALE
        loss = nn.functional.mse_loss(net(inputs(batch)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step == 1 or step % 25 == 0:
            recent = losses[-25:]
            print(f"step {step:4d}  loss {sum(recent) / len(recent):.4f} (mean of the last {len(recent)})", flush=True)
        t_load = time.perf_counter()
    dt = time.perf_counter() - t0
    net.eval()
    err = []
    with torch.no_grad():
        for batch in held_out:
            err.append(((net(inputs(batch)) - batch["pose"][:, :2] / SCALE) * SCALE).abs())
    mae = torch.cat(err).mean(0)
    n = min(20, len(losses))
    print(f"first {n} steps: mean loss {sum(losses[:n]) / n:.4f}; last {n}: {sum(losses[-n:]) / n:.4f}")
    print(
        f"held-out views (seed {a.seed + 1}): mean absolute error primary {mae[0]:.2f} deg, secondary {mae[1]:.2f} deg"
    )
    print(f"{len(losses)} steps of {a.batch} views in {dt:.1f} s, {100 * wait / dt:.0f} % of it waiting for views")


if __name__ == "__main__":
    main()
