"""``synxray serve`` requests: every field range-checked, bad messages named in one line; the display mapping."""

import json

import numpy as np
import pytest

from synxray.carm.geometry import Geometry
from synxray.serve.request import MAX_MESSAGE_BYTES, Limits, RequestError, ViewRequest, parse_request
from synxray.serve.simulator import decode_frame, default_pitch, display_image, encode_frame

LIM = Limits(max_size=512, box_mm=(100.0, 120.0, 140.0))


def _parse(obj, **kw):
    return parse_request(obj if isinstance(obj, str) else json.dumps(obj), LIM, **kw)


def test_valid_request_gives_the_geometry_and_needle():
    req = _parse(
        {
            "type": "render",
            "id": 7,
            "primary": -30.5,
            "secondary": 12,
            "inplane": 5,
            "sid": 600,
            "sdd": 1000,
            "pitch": 0.8,
            "size": 128,
            "projection": "cone",
            "model": "attenuation",
            "invert": True,
            "needle": {"entry": [50, 0, 70], "direction": [0, 3, 4], "depth": 10},
        }
    )
    assert req.id == 7 and req.model == "attenuation" and req.invert is True
    assert req.geometry() == Geometry(
        detector_shape=(128, 128),
        pixel_pitch=(0.8, 0.8),
        sid=600.0,
        sdd=1000.0,
        primary=-30.5,
        secondary=12.0,
        inplane=5.0,
    )
    hub, tip = req.needle_points()
    assert hub == (50.0, 0.0, 70.0)
    np.testing.assert_allclose(tip, (50.0, 6.0, 78.0), atol=1e-12)  # 10 mm along (0, 0.6, 0.8)


def test_missing_fields_take_the_defaults():
    defaults = ViewRequest(size=64, pitch=3.0, model="attenuation")
    req = parse_request('{"primary": 10}', LIM, defaults)
    assert (req.primary, req.size, req.pitch, req.model, req.needle) == (10.0, 64, 3.0, "attenuation", None)


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"primary": NaN}', "NaN is not allowed"),
        ('{"primary": Infinity}', "Infinity is not allowed"),
        ('{"secondary": -Infinity}', "-Infinity is not allowed"),
        ('{"primary": 1e999}', "primary must be finite"),
        ('{"primary": null}', "primary must be a number, got null"),
        ('{"primary": "30"}', 'primary must be a number, got "30"'),
        ('{"primary": true}', "primary must be a number, got true"),
        ('{"primary": 180.5}', "primary 180.5 is out of range; allowed -180 .. 180"),
        ('{"secondary": 95}', "secondary 95 is out of range; allowed -90 .. 90"),
        ('{"sid": 0}', "sid 0 is out of range"),
        ('{"sid": 900, "sdd": 800}', "sdd 800 mm is less than sid 900 mm"),
        ('{"pitch": 0.01}', "pitch 0.01 is out of range"),
        ('{"size": 100000}', "size 100000 is out of range; allowed 16 .. 512"),
        ('{"size": 64.5}', "size must be an integer"),
        ('{"size": 8}', "size 8 is out of range"),
        ('{"model": "dict"}', "model must be one of lut, attenuation, physics"),
        ('{"kvp": 30}', "kvp 30 is out of range; allowed 40 .. 150"),
        ('{"mas": 0}', "mas 0 is out of range"),
        ('{"mas": -1}', "mas -1 is out of range"),
        ('{"seed": -1}', "seed -1 is out of range"),
        ('{"seed": 2.5}', "seed must be an integer"),
        ('{"noise": "yes"}', "noise must be true or false"),
        ('{"projection": "fan"}', "projection must be one of cone, parallel"),
        ('{"splat": "cubic"}', "splat must be one of auto, nearest, bilinear, area"),
        ('{"format": "gif"}', "format must be one of png, jpeg"),
        ('{"quality": 5}', "quality 5 is out of range"),
        ('{"invert": 1}', "invert must be true or false"),
        ('{"width": 0}', "width 0 is out of range"),
        ('{"path": "/etc/passwd"}', "unknown request fields ['path']"),
        ('{"type": "load"}', "unknown message type"),
        ('{"primary": 3', "message is not valid JSON"),
        ("", "message is not valid JSON"),
        ("[1, 2]", "a request must be a JSON object, got list"),
        ('{"needle": {"entry": [0, 0, 0], "direction": [0, 0, 0], "depth": 5}}', "needle direction must not be zero"),
        ('{"needle": {"entry": [0, 0], "direction": [0, 1, 0], "depth": 5}}', "needle entry must be a list of 3"),
        ('{"needle": {"entry": [0, 0, 1e6], "direction": [0, 1, 0], "depth": 5}}', "needle entry axis 2"),
        ('{"needle": {"entry": [0, 0, 0], "direction": [0, 1, 0], "depth": 0}}', "needle depth 0 mm is out of range"),
        ('{"needle": {"entry": [0, 0, 0], "direction": [0, 1, 0]}}', "missing ['depth']"),
        ('{"needle": [1, 2, 3]}', "needle must be null or an object"),
    ],
)
def test_bad_requests_are_named(text, needle):
    with pytest.raises(RequestError) as exc:
        parse_request(text, LIM)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg


def test_error_keeps_the_request_id_when_readable():
    with pytest.raises(RequestError) as exc:
        _parse({"id": 42, "primary": 500})
    assert exc.value.request_id == 42
    with pytest.raises(RequestError) as exc:
        parse_request('{"id": 42, "primary": NaN}', LIM)
    assert exc.value.request_id is None  # not parseable at all


def test_message_size_is_capped():
    big = json.dumps({"primary": 1.0, "pad": "x" * MAX_MESSAGE_BYTES})
    with pytest.raises(RequestError, match=f"too large; at most {MAX_MESSAGE_BYTES} bytes"):
        parse_request(big, LIM)
    deep = "[" * 5000 + "]" * 5000  # under the cap but nested past the parser's recursion limit
    with pytest.raises(RequestError, match="not valid JSON|must be a JSON object"):
        parse_request(deep[: MAX_MESSAGE_BYTES // 2] + deep[-MAX_MESSAGE_BYTES // 2 :], LIM)
    with pytest.raises(RequestError, match="binary messages"):
        parse_request(b'{"primary": 1}', LIM)


def test_display_window_and_invert_against_float64():
    rng = np.random.default_rng(0)
    img = rng.uniform(-20, 300, (16, 16)).astype(np.float32)
    # default window: clip and drop fractions, as synxray carm / save_image write a PNG
    np.testing.assert_array_equal(
        display_image("lut", img, None, 127.5, 255.0, False),
        np.floor(np.clip(img.astype(np.float64), 0, 255)).astype(np.uint8),
    )
    level, width = 100.0, 50.0
    ref = np.clip((img.astype(np.float64) - (level - width / 2)) * 255.0 / width, 0, 255)
    got = display_image("lut", img, None, level, width, False).astype(np.int64)
    assert np.abs(got - np.floor(ref)).max() <= 1  # float32 arithmetic, then truncation
    got_inv = display_image("lut", img, None, level, width, True).astype(np.int64)
    assert np.abs(got_inv - np.floor(255.0 - ref)).max() <= 1
    # attenuation: line integral scaled so its 99.5th percentile is 255 (bone bright)
    p = rng.uniform(0, 4, (20, 20)).astype(np.float32)
    ref = np.clip(p.astype(np.float64) * 255.0 / np.percentile(p.astype(np.float64), 99.5), 0, 255)
    got = display_image("attenuation", np.exp(-p), p, 127.5, 255.0, False).astype(np.int64)
    assert np.abs(got - np.floor(ref)).max() <= 1


def test_frame_round_trip_and_bad_magic():
    header = {"id": 3, "geometry": Geometry().to_dict()}
    h, body = decode_frame(encode_frame(header, b"\x89PNG..."))
    assert h == header and body == b"\x89PNG..."
    assert Geometry.from_dict(h["geometry"]) == Geometry()
    with pytest.raises(ValueError, match="bad magic"):
        decode_frame(b"JUNK" + bytes(8))


def test_default_pitch_fits_the_volume():
    # a 300 mm cube, SID 750, SDD 1200: its near face (150 mm from the isocentre) spans half the detector
    pitch = default_pitch((301, 201, 151), (1.0, 1.5, 2.0), 256, 750.0, 1200.0)
    assert pitch == pytest.approx(1200.0 * 150.0 / 600.0 / 128.0)
    assert pitch >= 1200.0 / 600.0  # at least one 1 mm voxel's footprint at the near face (301 >= 256 voxels)


def test_physics_frames_follow_kvp_dose_and_seed():
    # physics views: the same request twice is the same frame image; another seed, kVp or dose another
    # image; without noise the seed does not matter; the image equals render_carm's own physics integral
    import io

    from PIL import Image

    from synxray.carm.projector import render_carm
    from synxray.ct.load import phantom_volume
    from synxray.serve.simulator import Simulator

    vol = phantom_volume(32)
    sim = Simulator(vol, size=32, max_size=64, backend="numba", input_args=["phantom:32"])

    def frame(**kw):
        req = _parse({"model": "physics", "size": 32, **kw}, defaults=sim.defaults)
        header, data = decode_frame(sim.render(req))
        return header, np.asarray(Image.open(io.BytesIO(data)), dtype=np.int64)

    h, a = frame(noise=True, seed=3, mas=0.05)
    assert (h["model"], h["kvp"], h["mas"], h["noise"], h["seed"], h["splat"]) == (
        "physics",
        120.0,
        0.05,
        True,
        3,
        None,
    )
    np.testing.assert_array_equal(frame(noise=True, seed=3, mas=0.05)[1], a)
    assert np.abs(frame(noise=True, seed=4, mas=0.05)[1] - a).mean() > 0.5
    quiet = frame()[1]
    np.testing.assert_array_equal(frame(seed=9)[1], quiet)
    assert np.abs(frame(kvp=60)[1] - quiet).max() > 0
    ref = render_carm(
        vol,
        _parse({"model": "physics", "size": 32}, defaults=sim.defaults).geometry(),
        model="physics",
        kvp=120.0,
        mas=1.0,
    ).integral.numpy()
    np.testing.assert_array_equal(quiet, display_image("physics", None, ref, 127.5, 255.0, False))


def test_auto_splat_renders_each_models_default_method():
    """The page's default splat "auto" is CarmProjector's default: rays for attenuation (the documented pixel),
    the area splat for lut; the frame's command line then names no splat, so `synxray carm` renders the same."""
    import numpy as np

    from synxray.carm.projector import render_carm
    from synxray.ct.load import phantom_volume
    from synxray.serve.simulator import Simulator

    vol = phantom_volume(24)
    sim = Simulator(vol, model="attenuation", size=32, max_size=64, backend="numba")
    assert sim.defaults.splat == "auto"
    att = sim.projector("attenuation", "auto")
    assert att.method == "joseph"
    assert sim.projector("lut", "auto").splat == "area" and sim.projector("attenuation", "area").method == "splat"
    g = sim.defaults.geometry()
    want = render_carm(vol, g, model="attenuation", backend="numba").integral.numpy()
    np.testing.assert_array_equal(att.render(g).integral.numpy(), want)
    assert "--splat" not in sim.command_line(sim.defaults)


def test_huge_integers_are_named_with_six_digits():
    with pytest.raises(RequestError) as e:
        parse_request('{"size": 1e308}', LIM)
    msg = str(e.value)
    assert "size 1e+308 is out of range; allowed 16 .." in msg and len(msg) < 120


def test_a_new_model_builds_its_levels_before_the_first_drag(monkeypatch):
    """Switching the page's model makes that model's projector with every level ready: its previews then build
    nothing (the first drag is warm), and every projector reads the one prepared volume."""
    from synxray.carm import rays
    from synxray.ct.load import phantom_volume
    from synxray.serve.simulator import Simulator

    sim = Simulator(phantom_volume(32), model="lut", size=32, max_size=64, backend="numba")
    made = []
    init = rays.RayProjector.__init__
    monkeypatch.setattr(rays.RayProjector, "__init__", lambda self, *a, **k: (made.append(1), init(self, *a, **k))[1])
    att = sim.projector("attenuation", "auto")  # the switch
    assert len(made) == att.max_level + 1 and att.max_level >= 1  # level 0 and every coarser one, now
    assert att.prepared is sim.prepared is sim.projector("lut", "auto").prepared
    g = sim.defaults.geometry()
    for L in range(att.max_level + 1):
        att.render(g, lod=L)
    assert len(made) == att.max_level + 1  # nothing built by the renders
