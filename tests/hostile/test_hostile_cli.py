"""Hostile input (issue 23): the last tracebacks, accepted nonsense, half-done outputs, DNS rebinding, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
import torch

from synxray.carm.geometry import MAX_DEG, MAX_MM, Geometry
from synxray.cli import main


def _err(capsys):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "elapsed" not in ln and ln.strip()]
    assert "Traceback" not in err
    return lines[-1] if lines else ""


# ---------------------------------------------------------------------------------------------------------------
# 4. tracebacks where one line belongs; 5. one rule per quantity
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "doc, needle",
    [
        ({"sid": 1e308, "sdd": 1e308}, "sid 1e+308 is out of range"),
        ({"principal_point": [1e308, 0]}, "principal_point 1e+308 is out of range"),
        ({"primary": 1e300}, "primary 1e+300 is out of range"),
        ({"isocenter": [0, 0, 10**400]}, "isocenter must be finite and at most"),
        ({"sid": 900.0, "sdd": 600.0}, "sdd 600 mm is less than sid 900 mm"),
    ],
)
@pytest.mark.parametrize("command", ["carm", "render"])
def test_geometry_nonsense_is_one_line_in_render_and_carm(tmp_path, capsys, command, doc, needle):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"detector_shape": [8, 8], "pixel_pitch": [2.0, 2.0], **doc}))
    assert main([command, "phantom:8", "--geometry", str(g), "-o", str(tmp_path / "x.png")]) == 2
    assert needle in _err(capsys)
    assert not (tmp_path / "x.png").exists()


def test_deeply_nested_geometry_json_is_one_line(tmp_path, capsys):
    g = tmp_path / "g.json"
    g.write_text("[" * 100000 + "]" * 100000)
    assert main(["carm", "phantom:8", "--geometry", str(g), "-o", str(tmp_path / "x.png")]) == 2
    assert "nested too deeply" in _err(capsys)


def test_the_cone_rule_sdd_at_least_sid_is_the_geometry_constructors():
    with pytest.raises(ValueError, match=r"sdd 500 mm is less than sid 750 mm"):
        Geometry(sid=750.0, sdd=500.0)
    Geometry(sid=750.0, sdd=750.0)  # the detector through the isocentre is allowed
    Geometry(sid=750.0, sdd=500.0, projection="parallel")  # unused by the parallel projection
    with pytest.raises(ValueError, match="out of range"):
        Geometry(pixel_pitch=(1.0, MAX_MM * 2))
    with pytest.raises(ValueError, match="out of range"):
        Geometry().with_pose(MAX_DEG * 1.5)


def test_carm_pose_and_lam_out_of_range_are_refused(tmp_path, capsys):
    out = str(tmp_path / "x.png")
    assert main(["carm", "phantom:8", "-o", out, "--pose", "1e308"]) == 2
    assert "primary 1e+308 is out of range" in _err(capsys)
    assert main(["carm", "phantom:8", "-o", out, "--lam", "1e308"]) == 2
    assert "lam must be a number in 0..1000" in _err(capsys)
    assert main(["render", "phantom:8", "-o", out, "--lam", "1e308"]) == 2
    assert "lam must be a number in 0..1000" in _err(capsys)


def test_sweep_with_huge_angles_is_one_line(tmp_path, capsys):
    assert (
        main(["sweep", "phantom:8", "-o", str(tmp_path / "s"), "--x", "0", "1e308", "1e307", "--y", "0", "0", "1"]) == 2
    )
    assert "angles must be at most 1e+06 degrees" in _err(capsys)
    assert not (tmp_path / "s").exists()


def test_sr_overrides_yaml_cannot_parse_and_a_bogus_device_are_one_line(tmp_path, capsys):
    cfg = "sr/configs/ttsr.yaml"
    for bad in ("train.max_steps=[", "train.max_steps=!!python/object/apply:os.system ['true']"):
        assert main(["sr", "train", cfg, bad]) == 2
        assert "cannot parse the config or an override as YAML" in _err(capsys)
    assert (
        main(
            ["sr", "infer", "--checkpoint", str(tmp_path / "x.pt"), "--lr", "a.png", "-o", "x.png", "--device", "bogus"]
        )
        == 2
    )
    assert "unknown torch device 'bogus'" in _err(capsys)


def _checkpoint(tmp_path, name, config, model=None):
    from synxray.sr.archs import build_network
    from synxray.sr.train import save_checkpoint

    if model is None:
        torch.manual_seed(0)
        model = build_network(
            {"type": "RCAN", "n_feats": 8, "n_resgroups": 1, "n_resblocks": 1, "reduction": 4}
        ).state_dict()
    p = tmp_path / name
    save_checkpoint(p, {"model": model, "config": config})
    return p


def _cfg(**network):
    return {
        "name": "x",
        "network": {"type": "RCAN", "n_feats": 8, "n_resgroups": 1, "n_resblocks": 1, "reduction": 4, **network},
    }


def test_malformed_checkpoint_configs_are_one_line(tmp_path):
    from synxray.sr.evaluate import load_model

    net, _ = load_model(_checkpoint(tmp_path, "ok.pt", _cfg()))  # the reference case loads
    assert sum(p.numel() for p in net.parameters()) > 0
    with pytest.raises(ValueError, match="do not match its network config"):
        load_model(_checkpoint(tmp_path, "empty.pt", _cfg(), model={}))
    with pytest.raises(ValueError, match=r"weight .* has shape .* but the config needs"):
        load_model(_checkpoint(tmp_path, "big.pt", _cfg(n_feats=10**7)))  # built on meta first: nothing allocated
    with pytest.raises(ValueError, match="config is invalid"):
        load_model(_checkpoint(tmp_path, "typo.pt", _cfg(n_feets=8)))
    with pytest.raises(ValueError, match="no network section"):
        load_model(_checkpoint(tmp_path, "nonet.pt", {"name": "x", "network": "RCAN"}))


def test_a_checkpoint_cannot_name_the_vgg19_weights_file_that_is_read(tmp_path, monkeypatch):
    import synxray.sr.archs as archs
    from synxray.sr.evaluate import load_model

    torch.manual_seed(0)
    net = archs.build_network({"type": "TTSR", "n_feats": 8, "n_res_blocks": (1, 1, 1, 1)})
    opened = []
    cfg = {
        "name": "x",
        "network": {"type": "TTSR", "n_feats": 8, "n_res_blocks": [1, 1, 1, 1], "vgg19_weights": "/etc/passwd"},
    }
    p = _checkpoint(tmp_path, "vgg.pt", cfg, model=net.state_dict())
    real_load = torch.load
    monkeypatch.setattr(archs.torch, "load", lambda f, *a, **k: opened.append(str(f)) or real_load(f, *a, **k))
    got, cfg_out = load_model(p)
    assert "/etc/passwd" not in opened and "vgg19_weights" not in cfg_out["network"]
    for k, v in net.state_dict().items():  # the weights are the checkpoint's own
        assert torch.equal(got.state_dict()[k], v)


# ---------------------------------------------------------------------------------------------------------------
# 6. half-done outputs
# ---------------------------------------------------------------------------------------------------------------
def test_carm_with_an_unwritable_geometry_path_leaves_no_image(tmp_path, capsys):
    (tmp_path / "ro").write_text("a file, not a folder")
    out = tmp_path / "out.png"
    assert main(["carm", "phantom:8", "-o", str(out), "--write-geometry", str(tmp_path / "ro" / "g.json")]) == 2
    line = _err(capsys)
    assert "--write-geometry" in line and ".part" not in line
    assert not out.exists()


def test_carm_removes_its_image_when_the_geometry_write_fails(tmp_path, capsys, monkeypatch):
    def fail(self, path):
        raise PermissionError(13, "Permission denied", str(path) + ".g.json.6a9jqaxk.part")

    monkeypatch.setattr(Geometry, "save", fail)
    out = tmp_path / "out.png"
    assert main(["carm", "phantom:8", "-o", str(out), "--write-geometry", str(tmp_path / "g.json")]) == 2
    line = _err(capsys)
    assert f"cannot write --write-geometry {tmp_path / 'g.json'}: Permission denied" in line and ".part" not in line
    assert not out.exists()


def test_manifest_paths_outside_the_dataset_are_refused(tmp_path):
    from synxray.datasets.manifest import contained_path, read_manifest

    (tmp_path / "images").mkdir()
    assert contained_path(tmp_path, "images/a.png") == tmp_path / "images" / "a.png"
    for bad in ("/etc/passwd", "../outside.png", "images/../../x.png", "C:\\x.png", "", 5):
        with pytest.raises(ValueError, match="dataset folder|non-empty text"):
            contained_path(tmp_path, bad)
    (tmp_path / "out.png").write_bytes(b"")
    os.symlink(tmp_path.parent, tmp_path / "images" / "up")
    with pytest.raises(ValueError, match="leads outside"):
        contained_path(tmp_path, "images/up/x.png")
    (tmp_path / "manifest.jsonl").write_text(json.dumps({"split": "train", "files": {"HR": "../x.png"}}) + "\n")
    with pytest.raises(ValueError, match=r"manifest.jsonl line 1 names '../x.png', outside the dataset folder"):
        read_manifest(tmp_path)


def test_sr_manifest_folder_cannot_read_outside(tmp_path):
    from PIL import Image

    from synxray.sr.data import FolderDataset

    Image.fromarray(np.zeros((16, 16), np.uint8)).save(tmp_path.parent / "secret.png")
    root = tmp_path / "ds"
    root.mkdir()
    (root / "manifest.jsonl").write_text(json.dumps({"HR": "../secret.png", "Ref": "../secret.png"}) + "\n")
    ds = FolderDataset(root)
    with pytest.raises(ValueError, match="outside the dataset folder"):
        ds[0]


# ---------------------------------------------------------------------------------------------------------------
# 2. DNS rebinding: a Host allow-list whatever the bind address
# ---------------------------------------------------------------------------------------------------------------
def test_host_allow_list_for_a_wildcard_bind():
    from synxray.serve.app import _host_name, allowed_hosts_for

    hosts = allowed_hosts_for("0.0.0.0", ["scanner.lan"])
    assert "*" not in hosts and {"127.0.0.1", "localhost", "::1", "scanner.lan"} <= set(hosts)
    assert "evil.com" not in hosts
    assert _host_name("[::1]:8000") == "::1" and _host_name("LocalHost.:80") == "localhost"
    for bad in (None, "", "::1", "[::1", "a:b:c", "evil.com:x", "x" * 300):
        assert _host_name(bad) is None
    with pytest.raises(ValueError, match="--allow-host"):
        allowed_hosts_for("0.0.0.0", ["*"])


def test_rebinding_host_is_refused_and_ipv6_loopback_accepted(vol16):
    pytest.importorskip("uvicorn")
    from urllib.error import HTTPError
    from urllib.request import Request, urlopen

    from synxray.serve import app as app_mod
    from synxray.serve.simulator import Simulator

    sim = Simulator(vol16, size=16, max_size=64, backend="numba")
    sock = app_mod.bind_socket("0.0.0.0", 0)
    server = app_mod.make_server(app_mod.create_app(sim, allowed_hosts=app_mod.allowed_hosts_for("0.0.0.0")))
    t = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    try:
        while not server.started:
            time.sleep(0.02)
        port = sock.getsockname()[1]
        with pytest.raises(HTTPError) as exc:
            urlopen(Request(f"http://127.0.0.1:{port}/", headers={"Host": f"evil.com:{port}"}), timeout=30)
        assert exc.value.code == 400
        with urlopen(Request(f"http://127.0.0.1:{port}/", headers={"Host": f"[::1]:{port}"}), timeout=30) as r:
            assert r.status == 200
    finally:
        server.should_exit = True
        t.join(30)
        sock.close()


@pytest.fixture(scope="module")
def vol16():
    import synxray

    return synxray.load_ct("phantom:16")


# ---------------------------------------------------------------------------------------------------------------
# 7. Ctrl-C within about a second in a long supersampled render
# ---------------------------------------------------------------------------------------------------------------
def test_supersampled_rounds_give_the_one_call_sums_bit_for_bit():
    from synxray.kernels import project_numba
    from synxray.kernels.fixed_point import fixed_matrix
    from synxray.parallel.rotation import rotation_matrix

    rng = np.random.default_rng(0)
    vol = rng.integers(0, 256, (37, 20, 23), dtype=np.uint8)
    wtab = (np.arange(256) / 255.0).astype(np.float32)
    q = fixed_matrix(rotation_matrix(23.0, -11.0))
    for splat in ("nearest", "bilinear"):
        kw = dict(method="splat", splat=splat, supersample=3)
        a = project_numba.accumulate(vol, wtab, q, (30, 31), 2, round_visits=0, **kw)  # one call
        b = project_numba.accumulate(vol, wtab, q, (30, 31), 2, round_visits=3000, **kw)  # rounds of one slice
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_ctrl_c_stops_a_supersampled_render_between_rounds(monkeypatch):
    import synxray
    from synxray.parallel import projector as pp

    vol = synxray.load_ct("phantom:64")
    p = synxray.Projector(vol, supersample=4, backend="numba")
    p.render((0.0, 0.0))  # compile
    calls = []
    from synxray.kernels import project_numba

    orig = project_numba.run_parts

    def counting(fn, parts):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during the third round
        return orig(fn, parts)

    monkeypatch.setattr(project_numba, "run_parts", counting)
    monkeypatch.setattr(project_numba, "ROUND_VISITS", 64 * 64 * 64)  # one slice per round: 64 rounds
    pp.COUNT_CACHE.clear()  # the count pass runs in rounds too
    with pytest.raises(KeyboardInterrupt):
        p.render((10.0, 5.0))
    assert 3 <= len(calls) <= 4  # stopped in the round after the signal, not after all 64
