"""Progressive frames over a live WebSocket: previews while requests keep coming, then the final frame of the
last request, equal to what its ``synxray carm`` command line writes."""

import io
import json
import shlex
import subprocess
import sys
import time

import numpy as np
from PIL import Image
from websockets.sync.client import connect

from synxray.ct.load import phantom_volume
from synxray.serve.app import serve_in_thread
from synxray.serve.simulator import Simulator, decode_frame

TIMEOUT = 60.0


def test_previews_then_the_final_frame_equal_to_its_command_line(tmp_path):
    vol = phantom_volume(64)  # what "phantom:64" loads
    sim = Simulator(
        vol, model="lut", size=64, max_size=64, backend="numba", input_args=["phantom:64"], budget_s=1e-3
    )  # nothing fits: every preview is a coarse one
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws", open_timeout=TIMEOUT) as ws:
        json.loads(ws.recv(timeout=TIMEOUT))  # hello
        for i in range(1, 21):  # a drag: 20 requests 1/60 s apart
            ws.send(json.dumps({"id": i, "primary": 2.0 * i}))
            time.sleep(1 / 60)
        frames = []
        end = time.monotonic() + TIMEOUT
        while time.monotonic() < end:
            msg = ws.recv(timeout=TIMEOUT)
            if isinstance(msg, bytes):
                h, data = decode_frame(msg)
                frames.append((h, data))
                if h["id"] == 20 and h["stage"] == "final":
                    break
    stages = [h["stage"] for h, _ in frames]
    assert "preview" in stages and stages[-1] == "final"
    previews = [h for h, _ in frames if h["stage"] == "preview"]
    assert all(h["lod"] > 0 or h["geometry"]["detector_shape"] != [64, 64] for h in previews)
    final, data = frames[-1]
    assert final["lod"] == 0 and final["geometry"]["detector_shape"] == [64, 64]
    assert final["geometry"]["primary"] == 40.0
    # the final frame is what its command line writes from the frame's geometry
    (tmp_path / "geometry.json").write_text(json.dumps(final["geometry"]))
    args = shlex.split(final["command"])
    assert args[:2] == ["synxray", "carm"]
    r = subprocess.run(
        [sys.executable, "-m", "synxray.cli", *args[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(
        np.asarray(Image.open(io.BytesIO(data))), np.asarray(Image.open(tmp_path / "view.png"))
    )


def _frames_until_final(ws, rid):
    out = []
    while True:
        msg = ws.recv(timeout=TIMEOUT)
        if isinstance(msg, bytes):
            h, _ = decode_frame(msg)
            out.append(h)
            if h["id"] == rid and h["stage"] == "final":
                return out


def test_a_slow_single_request_gets_a_preview_then_the_final_frame():
    """A request whose full-quality frame does not fit the budget (or was never timed) gets a preview first,
    even without a drag; a request whose final fits the budget gets the final frame at once."""
    vol = phantom_volume(32, fov_mm=48.0)
    sim = Simulator(vol, size=32, max_size=64, backend="numba", budget_s=1e-3)
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws", open_timeout=TIMEOUT) as ws:
        json.loads(ws.recv(timeout=TIMEOUT))
        ws.send(json.dumps({"id": 3, "primary": 10.0}))
        hs = _frames_until_final(ws, 3)
        assert [h["stage"] for h in hs] == ["preview", "final"] and hs[0]["lod"] > 0
        assert sim.final_estimate(sim.defaults) > sim.budget_s  # now timed: still too slow, still a preview
        time.sleep(0.5)
        ws.send(json.dumps({"id": 4, "primary": 12.0}))
        assert [h["stage"] for h in _frames_until_final(ws, 4)] == ["preview", "final"]
    sim = Simulator(vol, size=32, max_size=64, backend="numba", budget_s=10.0)
    sim.render(sim.defaults)  # timed: fits the budget
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws", open_timeout=TIMEOUT) as ws:
        json.loads(ws.recv(timeout=TIMEOUT))
        ws.send(json.dumps({"id": 5, "primary": 10.0}))
        (h,) = _frames_until_final(ws, 5)
    assert (h["id"], h["stage"], h["lod"], h["splat"]) == (5, "final", 0, "auto")  # auto: the serve default (lut: area)
