"""Geometry as data: JSON round trips, atomic saves, clear errors for bad values."""

import json

import pytest

from synxray.carm.geometry import Geometry


@pytest.mark.parametrize("projection", ["cone", "parallel"])
def test_geometry_json_round_trips(tmp_path, projection):
    g = Geometry(
        detector_shape=(300, 200),
        pixel_pitch=(0.31, 0.29),
        sid=812.5,
        sdd=1234.0,
        primary=-33.3,
        secondary=17.0,
        inplane=5.5,
        principal_point=(1.25, -0.5),
        isocenter=(10.0, 20.5, 30.25),
        projection=projection,
    )
    path = tmp_path / "g.json"
    g.save(path)
    assert Geometry.load(path) == g
    d = json.loads(path.read_text())
    assert d["sid"] == 812.5 and d["detector_shape"] == [300, 200] and d["projection"] == projection
    assert Geometry.from_json(Geometry().to_json()) == Geometry()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(sid=0.0), "sid must be > 0"),
        (dict(sdd=-1.0), "sdd must be > 0"),
        (dict(detector_shape=(0, 10)), "detector_shape entries must be >= 1"),
        (dict(pixel_pitch=(1.0, float("nan"))), "pixel_pitch must be finite"),
        (dict(projection="fan"), "unknown projection 'fan'"),
        (dict(isocenter=(1.0, 2.0)), "isocenter must have 3 coordinates"),
    ],
)
def test_bad_geometry_raises_clear_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Geometry(**kwargs)


def test_geometry_save_is_atomic(tmp_path, monkeypatch):
    import os

    path = tmp_path / "g.json"
    old = Geometry(sid=500.0)
    old.save(path)
    before = path.read_bytes()

    class Killed(Exception):
        pass

    def killed(*args, **kwargs):  # the writer dies after writing its bytes, before they replace the file
        raise Killed

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(Killed):
        Geometry(sid=900.0).save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before and Geometry.load(path) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.json"]  # no temporary left behind
    Geometry(sid=900.0).save(path)
    assert Geometry.load(path).sid == 900.0
