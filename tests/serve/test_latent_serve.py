"""Latent bug: a JSON integer too large for a float crashed the request parser with OverflowError.

``json.loads`` reads ``1000...0`` (400 digits, well under the 8 KiB message cap)
as a Python int; ``float()`` of it raises OverflowError, which is no
RequestError, so the server's reader task died and the page's connection
closed instead of getting the one-line error every other bad value gets.
"""

import json

import pytest
from websockets.sync.client import connect

from synxray.ct.load import phantom_volume
from synxray.serve.app import serve_in_thread
from synxray.serve.request import RequestError, parse_request
from synxray.serve.simulator import Simulator, decode_frame

BIG = "1" + "0" * 400  # 1e400 as a JSON integer: beyond float range (max ~1.8e308)


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"id": 7, "primary": %s}' % BIG, "primary must be finite, got inf"),
        ('{"id": 7, "sid": -%s}' % BIG, "sid must be finite, got -inf"),
        (
            '{"id": 7, "needle": {"entry": [%s, 0, 0], "direction": [1, 0, 0], "depth": 5}}' % BIG,
            "needle entry must hold 3 finite numbers",
        ),
        (
            '{"id": 7, "needle": {"entry": [0, 0, 0], "direction": [0, %s, 0], "depth": 5}}' % BIG,
            "needle direction must hold 3 finite numbers",
        ),
        (
            '{"id": 7, "needle": {"entry": [0, 0, 0], "direction": [1, 0, 0], "depth": %s}}' % BIG,
            "needle depth must be a finite number",
        ),
    ],
    ids=["primary", "sid", "needle-entry", "needle-direction", "needle-depth"],
)
def test_huge_integer_is_a_request_error(text, needle):
    with pytest.raises(RequestError, match=needle) as exc:
        parse_request(text)
    assert exc.value.request_id == 7


def test_large_but_representable_integer_is_range_checked():
    # 10**300 converts to a float: the usual out-of-range message, as before
    with pytest.raises(RequestError, match="primary 1e\\+300 is out of range; allowed -180 .. 180"):
        parse_request('{"primary": 1%s}' % ("0" * 300))
    assert parse_request('{"primary": 45}').primary == 45.0


def test_session_survives_a_huge_integer():
    sim = Simulator(phantom_volume(16, fov_mm=24.0), size=16, max_size=32, backend="numba")
    with serve_in_thread(sim) as addr, connect(f"ws://{addr}/ws") as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        ws.send('{"id": 3, "primary": %s}' % BIG)
        err = json.loads(ws.recv(timeout=30))  # before the fix: the connection closed here
        assert err == {"type": "error", "id": 3, "message": "primary must be finite, got inf"}
        ws.send('{"id": 4, "primary": 30}')
        header, _ = decode_frame(ws.recv(timeout=60))
        assert header["id"] == 4 and header["geometry"]["primary"] == 30.0
