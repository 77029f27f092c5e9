"""Latent bug: resuming a training run that had already reached ``train.max_steps`` trained one more step.

``Trainer.fit`` tested ``step >= max_steps`` only after a step, so rerunning a
finished run (``train.resume=auto``, e.g. a job retried after it succeeded)
took step ``max_steps + 1``, validated again and overwrote ``last.pt`` and
``best.pt`` with it.
"""

import hashlib
import json

import pytest

from synxray.sr.config import validate
from synxray.sr.data import PairDataset
from synxray.sr.train import Trainer, load_checkpoint
from tests.sr.test_sr_train import _views

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(out, **train):
    return validate(
        {
            "name": "tiny",
            "seed": 3,
            "device": "cpu",
            "network": {"type": "TTSR", "n_feats": 4, "n_res_blocks": [1, 1, 1, 1]},
            "losses": [{"type": "L1Loss", "weight": 1.0}],
            "train": {
                "epochs": 3,
                "batch_size": 2,
                "warmup_epochs": 0,
                "log_every": 1,
                "progress": False,
                "val_progress": False,
                "out_dir": str(out),
                **train,
            },
        }
    )


def _sets():
    v = _views(4)
    # 3 pairs x 2 crops = 6 items: 3 batches of 2 per epoch
    return {"train": PairDataset(v[:3], v[1:4], crop=16, crops_per_pair=2), "val": PairDataset(v[3:], v[:1])}


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("max_steps", [3, 4])  # 3: stopped at an epoch's end; 4: mid-epoch 2
def test_resuming_a_finished_run_does_nothing(tmp_path, max_steps):
    first = Trainer(_cfg(tmp_path, max_steps=max_steps), _sets()).fit()
    assert first["step"] == max_steps and first["finished"]
    files = {n: _digest(tmp_path / n) for n in ("last.pt", "best.pt", "log.jsonl", "val_per_image.csv")}
    again = Trainer(_cfg(tmp_path, max_steps=max_steps, resume="auto"), _sets())
    summary = again.fit()
    assert summary["step"] == max_steps and summary["finished"]  # before the fix: max_steps + 1
    assert again.step_losses == []
    assert {n: _digest(tmp_path / n) for n in files} == files
    assert load_checkpoint(tmp_path / "last.pt")["step"] == max_steps
    if max_steps == 4:
        # the guard must not stop a run resumed with a larger budget: steps 5 and 6 run and are logged
        more = Trainer(_cfg(tmp_path, max_steps=6, resume="auto"), _sets())
        assert more.fit()["step"] == 6
        assert [s for s, _ in more.step_losses] == [5, 6]
        rows = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3, 4, 5, 6]
