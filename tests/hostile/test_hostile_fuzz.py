"""Fuzz (issue 23): every geometry JSON and every serve request gives a result or one line of error.

Documents are drawn near the real schema (the right keys with hostile values: huge, tiny,
non-finite, wrong types, deep nesting) as well as arbitrary JSON, so most examples reach the
checks rather than stopping at "not an object".  "One line of error" is ``ValueError`` or
``TypeError`` (the CLI's exit 2) whose message has no newline.
"""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from synxray.carm.geometry import Geometry
from synxray.serve.request import Limits, RequestError, ViewRequest, parse_request

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_numbers = st.one_of(
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([0, -1, 1e-320, 1e308, -1e308, 2**31, 2**63, 16, 256, 750.0, 1200.0]),
)
_leaf = st.one_of(st.none(), st.booleans(), _numbers, st.text(max_size=8))
_json = st.recursive(
    _leaf,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12,
)
_value = st.one_of(_numbers, st.lists(_numbers, min_size=0, max_size=4), _json)

_GEOMETRY_KEYS = [
    "detector_shape",
    "pixel_pitch",
    "sid",
    "sdd",
    "primary",
    "secondary",
    "inplane",
    "principal_point",
    "isocenter",
    "projection",
    "kind",
    "version",
]


def _nested(depth):
    return "[" * depth + "]" * depth


def _documents(keys, extra_text):
    near = st.dictionaries(st.sampled_from(keys), _value, max_size=len(keys)).map(json.dumps)
    anything = _json.map(json.dumps)
    raw = st.one_of(
        st.text(max_size=40), st.integers(min_value=1, max_value=200000).map(_nested), st.sampled_from(extra_text)
    )
    return st.one_of(near, near, anything, raw)


def _one_line(exc):
    msg = str(exc)
    assert msg and "\n" not in msg, repr(msg)


@FUZZ
@given(
    _documents(
        _GEOMETRY_KEYS,
        ['{"sid": NaN}', '{"sid": Infinity}', '{"sdd": -Infinity}', "\ud800", "", '{"detector_shape": [1e400, 2]}'],
    )
)
def test_geometry_json_gives_a_geometry_or_one_line(text):
    try:
        g = Geometry.from_json(text)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
        return
    # a geometry that parses is usable: its maps are finite
    import numpy as np

    assert np.all(np.isfinite(g.matrix((4, 4, 4), (1.0, 1.0, 1.0))))
    if g.detector_shape[0] * g.detector_shape[1] <= 2**16:  # (H, W) float64 arrays: small detectors only
        assert np.all(np.isfinite(g.pixel_factor()))
    assert Geometry.from_json(g.to_json()) == g


_REQUEST_KEYS = sorted(set(ViewRequest.__dataclass_fields__) | {"type"})


@FUZZ
@given(
    _documents(
        _REQUEST_KEYS,
        [
            '{"sid": NaN}',
            '{"needle": {"entry": [0, 0, 0], "direction": [0, 0, 0], "depth": 1}}',
            "\ud800",
            '{"size": 1e400}',
        ],
    )
)
def test_serve_request_gives_a_request_or_one_line(text):
    try:
        req = parse_request(text, Limits(max_size=64, box_mm=(30.0, 30.0, 30.0)))
    except RequestError as exc:
        _one_line(exc)
        return
    g = req.geometry()  # every accepted request makes a valid geometry (the same rules)
    assert g.detector_shape == (req.size, req.size)


@pytest.mark.parametrize(
    "text",
    [
        '{"size": 10000000000000000000000000000000000000000}',
        '{"id": -1}',
        '{"sid": 5000, "sdd": 50}',
        '{"needle": {"entry": [1e308, 0, 0], "direction": [1, 0, 0], "depth": 5}}',
    ],
)
def test_known_hostile_requests_are_one_line(text):
    with pytest.raises(RequestError) as exc:
        parse_request(text)
    _one_line(exc.value)
