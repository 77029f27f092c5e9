"""``synxray serve`` against idle, slow and too many connections, and its access token off loopback.

The server runs on a background thread (:func:`synxray.serve.app.serve_in_thread`) with a short idle
time, so the closing is measured in seconds; the command-line cases run ``synxray serve`` itself.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from urllib.error import HTTPError
from urllib.request import Request, urlopen

import pytest

pytest.importorskip("uvicorn")

from websockets.exceptions import InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from synxray.serve.app import IDLE_S, MAX_CONNECTIONS, reachable_address, serve_in_thread  # noqa: E402
from synxray.serve.simulator import Simulator  # noqa: E402
from tests.hostile.hostile_child import assert_refused, run_cli  # noqa: E402

IDLE = 1.0  # the idle time of the test servers (s); the default is IDLE_S


@pytest.fixture(scope="module")
def sim():
    from synxray.ct.load import phantom_volume

    return Simulator(phantom_volume(16, fov_mm=32.0), size=16, max_size=64, backend="numba")


def _closed_after(sock: socket.socket, limit_s: float) -> float:
    """Seconds until the server closes ``sock`` (reads return b'' or reset), reading whatever it sends."""
    t0 = time.monotonic()
    sock.settimeout(0.1)
    while time.monotonic() - t0 < limit_s:
        try:
            if sock.recv(65536) == b"":
                return time.monotonic() - t0
        except TimeoutError:
            continue
        except ConnectionResetError:
            return time.monotonic() - t0
    raise AssertionError(f"the server kept the connection open for {limit_s} s")


def _raw(addr: str) -> socket.socket:
    host, port = addr.rsplit(":", 1)
    return socket.create_connection((host, int(port)), timeout=5)


def test_defaults_are_the_stated_limits():
    assert (IDLE_S, MAX_CONNECTIONS) == (30.0, 256)


def test_a_silent_connection_is_closed_after_the_idle_time(sim):
    with serve_in_thread(sim, idle_s=IDLE) as addr, _raw(addr) as s:
        waited = _closed_after(s, 10 * IDLE)
        assert IDLE * 0.9 <= waited < IDLE + 1.5, waited


def test_a_slowloris_head_is_closed_although_bytes_keep_coming(sim):
    with serve_in_thread(sim, idle_s=IDLE) as addr, _raw(addr) as s:
        s.sendall(f"GET / HTTP/1.1\r\nHost: {addr}\r\n".encode())
        t0, closed = time.monotonic(), False
        while time.monotonic() - t0 < 10 * IDLE:
            try:
                s.sendall(b"X")  # one header byte every 0.2 s: never idle, never a complete head
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
            s.settimeout(0.2)
            try:
                if s.recv(1) == b"":
                    closed = True
                    break
            except TimeoutError:
                pass
        waited = time.monotonic() - t0
        assert closed and waited < IDLE + 1.5, waited


def test_an_open_page_stays_through_the_idle_time_and_still_works(sim):
    with serve_in_thread(sim, idle_s=IDLE) as addr, connect(f"ws://{addr}/ws", open_timeout=30) as ws:
        assert '"hello"' in ws.recv(timeout=30)
        time.sleep(3.5 * IDLE)  # the client answers the server's pings in the background
        ws.send("{not json")
        assert '"error"' in ws.recv(timeout=10)  # the connection is alive and served


def test_keep_alive_requests_each_complete_their_head(sim):
    with serve_in_thread(sim, idle_s=IDLE) as addr:
        for _ in range(3):  # ordinary requests are untouched by the head rule
            with urlopen(f"http://{addr}/", timeout=10) as r:
                assert r.status == 200


def test_connections_past_the_cap_get_503_and_a_freed_slot_serves_again(sim):
    cap = 5
    with serve_in_thread(sim, idle_s=30.0, max_connections=cap) as addr:
        held = [_raw(addr) for _ in range(cap)]
        try:
            time.sleep(0.3)  # the server has accepted them
            with _raw(addr) as extra:
                extra.settimeout(5)
                assert extra.recv(100).startswith(b"HTTP/1.1 503 Service Unavailable")
                assert _closed_after(extra, 5) < 5
            with pytest.raises(HTTPError) as exc:
                urlopen(f"http://{addr}/", timeout=10)
            assert exc.value.code == 503
            held.pop().close()
            time.sleep(0.3)
            with urlopen(f"http://{addr}/", timeout=10) as r:
                assert r.status == 200
        finally:
            for s in held:
                s.close()


def test_a_token_is_required_and_the_page_carries_it_by_cookie(sim):
    token = "t0ken-for-this-test"
    with serve_in_thread(sim, token=token) as addr:
        for url in (f"http://{addr}/", f"http://{addr}/?token=wrong", f"http://{addr}/sim.js"):
            with pytest.raises(HTTPError) as exc:
                urlopen(url, timeout=10)
            assert exc.value.code == 403 and b"access token" in exc.value.read()
        with urlopen(f"http://{addr}/?token={token}", timeout=10) as r:
            assert r.status == 200
            cookie = r.headers["set-cookie"]
        assert f"={token}" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        jar = cookie.split(";", 1)[0]
        with urlopen(Request(f"http://{addr}/sim.js", headers={"Cookie": jar}), timeout=10) as r:
            assert r.status == 200  # the page's own requests carry the cookie
        with pytest.raises(InvalidStatus) as ws_exc, connect(f"ws://{addr}/ws", open_timeout=30):
            pass
        assert ws_exc.value.response.status_code == 403
        with connect(f"ws://{addr}/ws?token={token}", open_timeout=30) as ws:
            assert '"hello"' in ws.recv(timeout=30)
        with connect(f"ws://{addr}/ws", open_timeout=30, additional_headers={"Cookie": jar}) as ws:
            assert '"hello"' in ws.recv(timeout=30)


def test_reachable_address_is_never_a_wildcard():
    assert reachable_address("10.1.2.3") == "10.1.2.3"
    for wild in ("0.0.0.0", "::"):
        a = reachable_address(wild)
        assert a and a not in ("0.0.0.0", "::", "")


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--idle-timeout", "0"], "--idle-timeout 0 is out of range; use 1..3600 seconds"),
        (["--idle-timeout", "nan"], "--idle-timeout nan is out of range"),
        (["--max-connections", "0"], "--max-connections 0 is out of range; use 1..65536"),
    ],
)
def test_bad_connection_options_are_one_line(tmp_path, argv, needle):
    assert_refused(run_cli(["serve", "phantom:16", "--port", "0", *argv], cwd=tmp_path), needle)


def test_serve_on_all_interfaces_prints_a_real_address_with_a_token():
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "synxray.cli",
            "serve",
            "phantom:16",
            "--size",
            "16",
            "--host",
            "0.0.0.0",
            "--port",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"open http://([^/:\s]+):(\d+)/\?token=([A-Za-z0-9_-]{16,}) ", line)
        assert m, f"unexpected line {line!r}; stderr: {proc.stderr.read() if proc.poll() is not None else ''}"
        host, port, token = m.groups()
        assert host not in ("0.0.0.0", "localhost") and not host.startswith("127.")
        base = f"http://127.0.0.1:{port}/"
        with pytest.raises(HTTPError) as exc:
            urlopen(base, timeout=30)
        assert exc.value.code == 403
        with urlopen(Request(f"{base}?token={token}", headers={"Host": f"{host}:{port}"}), timeout=30) as r:
            assert r.status == 200  # the printed address is one the server answers to
    finally:
        proc.terminate()
        proc.wait(30)
