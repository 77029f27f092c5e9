"""The Dask path: a LocalCluster of 2 worker processes builds the same dataset as the local path."""

import json
from pathlib import Path

import distributed  # a core dependency (pyproject.toml)

from synxray.cli import main

ARGS = [
    "--ct",
    "phantom:48",
    "phantom:40",
    "--patient",
    "a",
    "b",
    "--image-size",
    "64",
    "--crop-size",
    "16",
    "--limit",
    "10",
    "--block",
    "2",
    "--test-groups",
    "3",
    "--seed",
    "11",
    "--quiet",
]


def _tree(root):
    root = Path(root)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _resident_volumes():
    from synxray.datasets import generate

    return len(generate._PROJECTORS)


def test_local_cluster_matches_local_path(tmp_path):
    local = tmp_path / "local"
    assert main(["dataset", "refsr", *ARGS, "--workers", "1", "-o", str(local)]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            dask_out = tmp_path / "dask"
            args = [*ARGS, "--scheduler", cluster.scheduler_address, "-o", str(dask_out)]
            assert main(["dataset", "refsr", *args]) == 0
            # both worker processes rendered (each keeps the projectors of the series it worked on)
            held = client.run(_resident_volumes)
            assert len(held) == 2 and all(n >= 1 for n in held.values()), held
    a, b = _tree(local), _tree(dask_out)
    assert a["manifest.jsonl"] == b["manifest.jsonl"]
    assert a == b
    header = json.loads(a["dataset.json"])
    assert header["counts"]["records"] == {"train": 50, "test": 3}
    assert main(["dataset", "verify", str(dask_out)]) == 0


def test_unreachable_scheduler_is_one_line(tmp_path, capsys):
    out = tmp_path / "x"
    args = [*ARGS, "--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "2", "-o", str(out)]
    assert main(["dataset", "refsr", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot reach the Dask scheduler" in err[0]
