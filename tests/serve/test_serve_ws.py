"""``synxray serve`` over a real WebSocket on 127.0.0.1: frames equal the library's render, newest request only,
one render at a time, errors answered while the connection keeps serving, foreign origins refused."""

import io
import json
import socket
import threading
import time

import numpy as np
import pytest
from PIL import Image
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from synxray.carm.geometry import Geometry
from synxray.carm.needle import Needle
from synxray.carm.projector import render_carm
from synxray.ct.load import phantom_volume
from synxray.serve.app import WS_MAX_BYTES, serve_in_thread
from synxray.serve.simulator import Simulator, decode_frame

TIMEOUT = 30.0


@pytest.fixture(scope="module")
def vol():
    return phantom_volume(32, fov_mm=48.0)  # 1.5 mm voxels: a 46.5 mm box


def _recv(ws, kind, timeout=TIMEOUT):
    """The next message of ``kind`` ("frame": the next final frame, previews skipped; or a text type), as
    (header/message, image bytes or None)."""
    end = time.monotonic() + timeout
    while True:
        msg = ws.recv(timeout=max(0.1, end - time.monotonic()))
        if isinstance(msg, bytes):
            if kind == "frame":
                h, data = decode_frame(msg)
                if h["stage"] == "final":  # a request whose final frame is slow gets a preview first
                    return h, data
            continue
        m = json.loads(msg)
        if m["type"] == kind:
            return m, None
        if m["type"] == "error":
            raise AssertionError(f"server error while waiting for {kind}: {m['message']}")


def _png(data):
    return np.asarray(Image.open(io.BytesIO(data)))


def test_frame_is_the_library_render(vol, backend_device):
    backend, device = backend_device
    sim = Simulator(
        vol, splat="nearest", size=32, max_size=64, backend=backend, device=device, input_args=["phantom:32"]
    )
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws", open_timeout=TIMEOUT) as ws:
        hello, _ = _recv(ws, "hello")
        assert hello["shape"] == [32, 32, 32] and hello["defaults"]["size"] == 32
        assert hello["box_mm"] == [46.5, 46.5, 46.5]
        needle = {"entry": [23.25, 0.0, 23.25], "direction": [0, 1, 0], "depth": 30.0}
        ws.send(
            json.dumps(
                {
                    "id": 5,
                    "primary": 25.0,
                    "secondary": -10.0,
                    "inplane": 15.0,
                    "sid": 700,
                    "sdd": 1100,
                    "pitch": 2.5,
                    "invert": True,
                    "needle": needle,
                }
            )
        )
        header, data = _recv(ws, "frame")
        g = Geometry(
            detector_shape=(32, 32),
            pixel_pitch=(2.5, 2.5),
            sid=700.0,
            sdd=1100.0,
            primary=25.0,
            secondary=-10.0,
            inplane=15.0,
        )
        assert header["id"] == 5 and Geometry.from_dict(header["geometry"]) == g
        assert header["needle"] == {"hub": [23.25, 0.0, 23.25], "tip": [23.25, 30.0, 23.25]}
        # reference: the library's one-call render and the fluoroscopy look of SPEC 4
        ref = (
            render_carm(
                vol,
                g,
                needle=Needle((23.25, 0.0, 23.25), (23.25, 30.0, 23.25)),
                splat="nearest",
                backend=backend,
                device=device,
            )
            .image.cpu()
            .numpy()
        )
        expect = (255.0 - np.clip(ref.astype(np.float64), 0, 255)).astype(np.uint8)
        assert expect.std() > 10
        np.testing.assert_array_equal(_png(data), expect)
        assert header["render_ms"] > 0 and "--needle 23.25 0.0 23.25 23.25 30.0 23.25" in header["command"]

        ws.send(json.dumps({"id": 6, "model": "attenuation", "splat": "area", "format": "jpeg", "quality": 95}))
        header, data = _recv(ws, "frame")
        assert header["id"] == 6 and header["format"] == "jpeg" and data[:2] == b"\xff\xd8"
        assert header["splat"] == "area" and "--splat area" in header["command"]
        g = Geometry(detector_shape=(32, 32), pixel_pitch=(sim.defaults.pitch,) * 2)
        p = (
            render_carm(vol, g, model="attenuation", splat="area", backend=backend, device=device)
            .integral.cpu()
            .numpy()
        )
        ref = np.clip(p.astype(np.float64) * 255.0 / np.percentile(p, 99.5), 0, 255)
        assert np.abs(_png(data).astype(np.float64) - ref).mean() < 3.0  # JPEG q95 on a 32^2 image


class _SlowSimulator(Simulator):
    """Renders like Simulator but holds the render thread for ``delay`` s, counting overlapping renders."""

    delay = 0.4

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.active = 0
        self.most = 0
        self.rendered = []
        self._lock = threading.Lock()

    def _held(self, req, call):
        with self._lock:
            self.active += 1
            self.most = max(self.most, self.active)
        try:
            time.sleep(self.delay)
            self.rendered.append(req.id)
            return call()
        finally:
            with self._lock:
                self.active -= 1

    def render(self, req, extra=None):
        return self._held(req, lambda: super(_SlowSimulator, self).render(req, extra))

    def render_preview(self, req, extra=None):  # request 6 ends a burst: a preview (then its final frame)
        return self._held(req, lambda: super(_SlowSimulator, self).render_preview(req, extra))

    def final_estimate(self, req):  # its final frames count as fitting the budget: a request after a pause
        return 0.0  # is rendered at full quality at once (previews of slow finals: test_serve_progressive.py)


def test_newest_request_only_and_one_render_at_a_time(vol):
    sim = _SlowSimulator(vol, size=16, max_size=64, backend="numba")
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws") as a, connect(f"ws://{addr}/ws") as b:
        _recv(a, "hello")
        _recv(b, "hello")
        a.send(json.dumps({"id": 1, "primary": 1.0}))
        end = time.monotonic() + TIMEOUT
        while sim.active == 0 and time.monotonic() < end:
            time.sleep(0.005)
        for i in range(2, 7):  # all five arrive while request 1 renders (0.4 s)
            a.send(json.dumps({"id": i, "primary": float(i)}))
        b.send(json.dumps({"id": 100}))
        got = []
        while not got or got[-1][0] != 6:
            h, _ = _recv(a, "frame")
            got.append((h["id"], h["geometry"]["primary"], h["dropped"]))
        hb, _ = _recv(b, "frame")
    assert [g[:2] for g in got] == [(1, 1.0), (6, 6.0)]  # 2..5 superseded, never rendered
    assert got[-1][2] == 4 and hb["id"] == 100
    # two pages, never two renders at once
    assert sorted(set(sim.rendered)) == [1, 6, 100] and sim.most == 1


def test_bad_messages_answered_and_the_next_request_renders(vol):
    sim = Simulator(vol, size=16, max_size=64, backend="numba")
    with serve_in_thread(sim) as addr:
        with connect(f"ws://{addr}/ws", max_size=None) as ws:
            _recv(ws, "hello")
            for text, needle in [
                ('{"id": 1, "primary": NaN}', "NaN is not allowed"),
                ('{"id": 2, "size": 100000}', "size 100000 is out of range; allowed 16 .. 64"),
                ('{"id": 3, "primary": ', "not valid JSON"),
                (json.dumps({"id": 4, "x": "y" * 20000}), "too large"),
                (b"\x00\x01", "binary messages"),
            ]:
                ws.send(text)
                err, _ = _recv(ws, "error")
                assert needle in err["message"]
            assert err["id"] is None
            ws.send('{"id": 9, "primary": 40}')
            h, data = _recv(ws, "frame")
            assert h["id"] == 9 and h["geometry"]["primary"] == 40.0 and _png(data).shape == (16, 16)
            # over the transport cap: the connection is closed (1009)...
            ws.send("x" * (WS_MAX_BYTES + 10))
            with pytest.raises(ConnectionClosed) as exc:
                while True:
                    ws.recv(timeout=TIMEOUT)
            assert exc.value.rcvd is not None and exc.value.rcvd.code == 1009
        # ...and the server keeps serving new connections
        with connect(f"ws://{addr}/ws") as ws:
            _recv(ws, "hello")
            ws.send('{"id": 1}')
            assert _recv(ws, "frame")[0]["id"] == 1


def test_foreign_origin_refused_and_page_served(vol):
    from urllib.error import HTTPError
    from urllib.request import Request, urlopen

    sim = Simulator(vol, size=16, max_size=64, backend="numba")
    with serve_in_thread(sim) as addr:
        with pytest.raises(InvalidStatus) as exc:
            connect(f"ws://{addr}/ws", origin="http://evil.example", open_timeout=TIMEOUT)
        assert exc.value.response.status_code == 403
        with connect(f"ws://{addr}/ws", origin=f"http://{addr}") as ws:
            assert _recv(ws, "hello")[0]["type"] == "hello"
        with urlopen(f"http://{addr}/", timeout=TIMEOUT) as r:
            assert r.status == 200 and b'id="view"' in r.read()
            assert "script-src 'self'" in r.headers["Content-Security-Policy"]
        # a page reached under another host name (DNS rebinding to 127.0.0.1) gets nothing
        port = addr.rsplit(":", 1)[1]
        with pytest.raises(HTTPError) as exc:
            urlopen(Request(f"http://{addr}/", headers={"Host": f"evil.example:{port}"}), timeout=TIMEOUT)
        assert exc.value.code == 400
        with socket.create_connection(("127.0.0.1", int(port)), timeout=TIMEOUT) as sock:
            with pytest.raises(InvalidStatus) as exc:  # same origin as its Host, but not a name we answer to
                connect(
                    f"ws://evil.example:{port}/ws",
                    sock=sock,
                    origin=f"http://evil.example:{port}",
                    open_timeout=TIMEOUT,
                )
            assert exc.value.response.status_code == 400


class _FailingOnce(Simulator):
    failed = False

    def render(self, req, extra=None):
        if not self.failed:
            self.failed = True
            raise RuntimeError("kernel launch failed")
        return super().render(req, extra)


def test_a_failed_render_is_reported_and_the_session_goes_on(vol, capfd):
    sim = _FailingOnce(vol, size=16, max_size=64, backend="numba")
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws") as ws:
        _recv(ws, "hello")
        ws.send('{"id": 1}')
        err, _ = _recv(ws, "error")
        assert err["id"] == 1 and "RuntimeError: kernel launch failed" in err["message"]
        ws.send('{"id": 2, "primary": 10}')
        assert _recv(ws, "frame")[0]["id"] == 2
    assert "kernel launch failed" in capfd.readouterr().err  # the traceback goes to the server's log
