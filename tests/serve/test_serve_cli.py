"""``synxray serve`` on the command line: serves the page on 127.0.0.1, stops cleanly on Ctrl-C, bad options exit 2."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
from urllib.request import urlopen

import pytest
from websockets.sync.client import connect

from synxray.cli import main


def test_serve_starts_serves_and_stops_on_ctrl_c():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "synxray.cli", "serve", "phantom:24", "--size", "32", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()  # blocks until the server is up (or the process died)
        m = re.search(r"open http://127\.0\.0\.1:(\d+)/", line)
        assert m, f"unexpected first line {line!r}; stderr: {proc.stderr.read() if proc.poll() is not None else ''}"
        with urlopen(f"http://127.0.0.1:{m.group(1)}/", timeout=30) as r:
            assert r.status == 200 and b"synxray C-arm simulator" in r.read()
        with connect(f"ws://127.0.0.1:{m.group(1)}/ws", open_timeout=30) as ws:  # a page still connected
            ws.send('{"id": 1, "primary": 30}')
            assert isinstance(ws.recv(timeout=30), str)  # hello
            assert isinstance(ws.recv(timeout=30), bytes)  # the frame
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "synxray serve: stopped" in out
    assert "Traceback" not in err and "KeyboardInterrupt" not in err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--size", "8"], "--size 8 is out of range; use 16..1024"),
        (["--size", "600", "--max-size", "512"], "--size 600 is out of range; use 16..512"),
        (["--port", "70000"], "--port 70000 is out of range"),
        (["--backend", "cuda"], "unknown backend 'cuda'"),
    ],
)
def test_bad_options_exit_2_with_one_line(argv, needle, capsys):
    assert main(["serve", "phantom:16", "--port", "0", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_busy_port_exits_2_before_loading(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        t = time.monotonic()
        assert main(["serve", "no/such/ct", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"cannot listen on 127.0.0.1:{port}" in err and time.monotonic() - t < 10
    assert main(["serve", "no/such/ct", "--port", "0"]) == 2  # the missing CT is named once the port is free
    assert "no/such/ct" in capsys.readouterr().err
