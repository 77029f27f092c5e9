"""DDP under torchrun: 2 CPU processes on gloo equal one process with the combined batch."""

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


WORKER = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import numpy as np, torch
    from synxray.sr.config import validate
    from synxray.sr.data import PairDataset
    from synxray.sr.train import Trainer

    out, batch = sys.argv[1], int(sys.argv[2])
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (16, 16), dtype=np.uint8) for _ in range(4)]
    cfg = validate({"name": "ddp", "seed": 1, "device": "cpu",
                    "network": {"type": "RCAN", "n_feats": 8, "n_resgroups": 1, "n_resblocks": 1, "reduction": 4},
                    "losses": [{"type": "L1Loss"}, {"type": "DualLoss", "weight": 0.5, "n_feats": 4}],
                    "train": {"epochs": 1, "max_steps": 2, "batch_size": batch, "lr": 1e-3, "progress": False,
                              "threads": 1, "out_dir": out}})
    tr = Trainer(cfg, {"train": PairDataset(views, views), "val": PairDataset(views[:1], views[:1])})
    init = {k: v.clone() for k, v in tr.net.state_dict().items()}
    tr.fit()
    Path(out).mkdir(parents=True, exist_ok=True)  # only rank 0 writes the run folder
    torch.save({"net": tr.net.state_dict(), "dual": tr.losses[1].state_dict(), "init": init, "world": tr.world,
                "ddp": type(tr.model).__name__}, f"{out}/rank{tr.rank}.pt")
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_match_one_process(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    ddp = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node=2",
            "--nnodes=1",
            f"--master_port={_free_port()}",
            str(script),
            str(tmp_path / "ddp"),
            "1",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ddp.returncode == 0, ddp.stderr[-2000:]
    single = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "one"), "2"], env=env, capture_output=True, text=True, timeout=300
    )
    assert single.returncode == 0, single.stderr[-2000:]
    r0, r1 = (torch.load(tmp_path / "ddp" / f"rank{r}.pt") for r in (0, 1))
    one = torch.load(tmp_path / "one" / "rank0.pt")
    assert r0["world"] == 2 and r0["ddp"] == "DistributedDataParallel" and one["ddp"] == "RCAN"
    for k in r0["net"]:
        assert torch.equal(r0["net"][k], r1["net"][k]), k  # replicas stay in sync
        torch.testing.assert_close(r0["net"][k], one["net"][k], rtol=1e-4, atol=1e-5)
    for k in r0["dual"]:  # the dual model is synced by all-reduce outside DDP
        assert torch.equal(r0["dual"][k], r1["dual"][k])
        torch.testing.assert_close(r0["dual"][k], one["dual"][k], rtol=1e-4, atol=1e-5)
    assert any(not torch.equal(r0["net"][k], r0["init"][k]) for k in r0["net"])
    assert (tmp_path / "ddp" / "last.pt").is_file()
