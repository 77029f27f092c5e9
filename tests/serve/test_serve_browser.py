"""``synxray serve`` in a real headless Chromium (Debian's ``chromium``, driven by Playwright).

The page loads, a frame arrives and is shown, a slider and the arrow keys turn the C-arm (image and
geometry readout change), the saved PNG and geometry JSON give the same image through ``synxray carm``,
and malformed messages show an error on the page while the next valid request still renders.
Skipped only where no Chromium is installed (``apt-get install chromium``, see ``.ci/run``).
"""

import io
import json
import os
import shlex
import shutil
import tempfile
import time

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import sync_playwright

from synxray.cli import main
from synxray.ct.load import phantom_volume
from synxray.serve.app import serve_in_thread
from synxray.serve.simulator import Simulator

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
WAIT_MS = 30000


def chromium_path():
    """Debian's chromium (or ``$SYNXRAY_CHROMIUM``), None where none is installed."""
    env = os.environ.get("SYNXRAY_CHROMIUM")
    if env:
        return env
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.fixture(scope="module")
def browser():
    exe = chromium_path()
    if exe is None:
        pytest.skip("no Chromium installed: apt-get install chromium (as .ci/run does) or set SYNXRAY_CHROMIUM")
    with tempfile.TemporaryDirectory(prefix="synxray-chromium-") as profile, sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile,
            executable_path=exe,
            headless=True,
            args=FLAGS,
            accept_downloads=True,
            bypass_csp=True,
            viewport={"width": 1150, "height": 900},
        )
        yield ctx
        ctx.close()


@pytest.fixture(scope="module")
def server():
    sim = Simulator(phantom_volume(64), size=64, max_size=128, backend="numba", input_args=["phantom:64"])
    with serve_in_thread(sim) as addr:
        yield addr


@pytest.fixture
def page(browser, server):
    pg = browser.new_page()
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(f"http://{server}/")
    # the first frame may be a preview: wait for its final frame, after which nothing more arrives unasked
    pg.wait_for_function(
        "() => window.synxraySim && window.synxraySim.frames >= 1 && window.synxraySim.last.header.stage !== 'preview'",
        timeout=WAIT_MS,
    )
    yield pg
    pg.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def _frame_png(pg) -> np.ndarray:
    data = pg.evaluate("() => Array.from(window.synxraySim.last.bytes)")
    return np.asarray(Image.open(io.BytesIO(bytes(data))))


def _shown(pg) -> np.ndarray:
    """What the <img> element shows, read back through a canvas (red channel of the gray image)."""
    rgba = pg.evaluate("""async () => {
        const im = document.getElementById('view'); await im.decode();
        const c = document.createElement('canvas'); c.width = im.naturalWidth; c.height = im.naturalHeight;
        const x = c.getContext('2d'); x.drawImage(im, 0, 0);
        return [c.width, c.height, Array.from(x.getImageData(0, 0, c.width, c.height).data)]; }""")
    w, h, data = rgba
    return np.asarray(data, dtype=np.uint8).reshape(h, w, 4)[..., 0]


def _width(img) -> int:
    """Columns spanned by the non-black pixels."""
    cols = np.flatnonzero(img.max(axis=0) > 0)
    return int(cols[-1] - cols[0] + 1)


_FINAL = "window.synxraySim.last.header.stage !== 'preview'"  # previews come first while a pose is new


def _wait_pose(pg, key, value):
    pg.wait_for_function(
        f"() => window.synxraySim.last.header.geometry.{key} === {float(value)!r} && {_FINAL}", timeout=WAIT_MS
    )


def test_page_loads_and_shows_a_frame(page):
    assert page.title() == "synxray C-arm simulator"
    img = _frame_png(page)
    assert img.shape == (64, 64) and img.dtype == np.uint8 and img.std() > 10
    np.testing.assert_array_equal(_shown(page), img)  # the page shows the frame it received, unaltered
    assert "LAO/RAO 0.0\u00b0" in page.text_content("#geometry")
    assert float(page.text_content("#render-ms").split()[0]) > 0
    assert "phantom:64" in page.text_content("#volume-info")


def test_slider_changes_image_and_geometry(page):
    before = _frame_png(page).astype(np.int64)
    page.locator('input[type=range][name="primary"]').fill("35")
    _wait_pose(page, "primary", 35)
    after = _frame_png(page).astype(np.int64)
    assert np.abs(after - before).mean() > 5  # a 35 degree turn moves the anatomy
    np.testing.assert_array_equal(_shown(page), after)
    assert "LAO/RAO 35.0\u00b0" in page.text_content("#geometry")
    assert page.input_value('input[type=number][name="primary"]') == "35"
    # zoom: twice the pixel pitch halves the head's width on the detector
    pitch = page.evaluate("() => window.synxraySim.hello.defaults.pitch")
    page.locator('input[type=number][name="pitch"]').fill(str(2 * pitch))
    page.locator('input[type=number][name="pitch"]').dispatch_event("input")
    page.wait_for_function(
        f"() => window.synxraySim.last.header.geometry.pixel_pitch[0] === {2 * pitch!r} && {_FINAL}", timeout=WAIT_MS
    )
    zoomed = _frame_png(page)
    ratio = _width(zoomed) / _width(after)
    assert 0.4 < ratio < 0.6, ratio
    assert f"64x64 px of {2 * pitch!r} mm" in page.text_content("#geometry")


def test_keyboard_turns_the_carm(page):
    before = _frame_png(page).astype(np.int64)
    page.click("#view")  # focus on the page, not in a number field
    for _ in range(3):
        page.keyboard.press("ArrowRight")
    _wait_pose(page, "primary", 3)
    page.keyboard.press("Shift+ArrowUp")
    _wait_pose(page, "secondary", 10)
    page.keyboard.press("ArrowLeft")
    _wait_pose(page, "primary", 2)
    assert "LAO/RAO 2.0\u00b0  cranial/caudal 10.0\u00b0" in page.text_content("#geometry")
    assert page.input_value('input[type=range][name="secondary"]') == "10"
    assert np.abs(_frame_png(page).astype(np.int64) - before).mean() > 1


@pytest.mark.parametrize(
    "model, transport, splat", [("lut", "png", "nearest"), ("attenuation", "jpeg", "area"), ("physics", "png", None)]
)
def test_saved_view_and_geometry_render_the_same_image_through_carm(page, tmp_path, model, transport, splat):
    page.select_option('select[name="model"]', model)
    if splat is not None:
        page.select_option('select[name="splat"]', splat)
    else:  # physics: 80 kVp, 0.5 mAs, noise seed 7 -- the command line must give the same noisy image
        page.locator('input[type=number][name="kvp"]').fill("80")
        page.locator('input[type=number][name="mas"]').fill("0.5")
        page.locator('input[type=number][name="seed"]').fill("7")
        page.check('input[name="noise"]')
    page.select_option('select[name="format"]', transport)
    page.check('input[name="invert"]')
    page.check('input[name="needle"]')
    page.locator('input[type=range][name="secondary"]').fill("-12.5")
    page.locator('input[type=range][name="primary"]').fill("-40")
    _wait_pose(page, "primary", -40)
    header = page.evaluate("() => window.synxraySim.last.header")
    assert (header["model"], header["format"], header["splat"]) == (model, transport, splat)
    assert header["needle"] is not None
    if model == "physics":
        assert (header["kvp"], header["mas"], header["noise"], header["seed"]) == (80.0, 0.5, True, 7)
    with page.expect_download() as dl:
        page.click("#save-png")  # a JPEG view is rendered again as PNG for the file
    dl.value.save_as(tmp_path / "view.png")
    with page.expect_download() as dl:
        page.click("#save-geometry")
    dl.value.save_as(tmp_path / "geometry.json")
    saved = json.loads((tmp_path / "geometry.json").read_text())
    assert (saved["primary"], saved["secondary"], saved["kind"]) == (-40.0, -12.5, "synxray.carm.Geometry")

    # the command line the page shows, run in this process with the saved files
    cmd = shlex.split(page.text_content("#command"))
    assert cmd[:3] == ["synxray", "carm", "phantom:64"] and "--invert" in cmd and "--needle" in cmd
    if model == "physics":
        assert cmd[cmd.index("--kvp") + 1] == "80.0" and cmd[cmd.index("--seed") + 1] == "7" and "--noise" in cmd
    args = [str(tmp_path / "geometry.json") if a == "geometry.json" else a for a in cmd[1:]]
    args[args.index("-o") + 1] = str(tmp_path / "cli.png")
    assert main(args) == 0
    page_png = np.asarray(Image.open(tmp_path / "view.png"))
    cli_png = np.asarray(Image.open(tmp_path / "cli.png"))
    assert page_png.shape == cli_png.shape == (64, 64) and page_png.std() > 10
    np.testing.assert_array_equal(page_png, cli_png)


def test_malformed_messages_show_an_error_and_the_next_request_renders(page):
    cases = [
        ('{"id": 900, "type": "render", "primary": NaN}', "NaN is not allowed"),
        ('{"id": 901, "type": "render", "size": 1000000000}', "size 1e+09 is out of range"),
        ('{"id": 902, "type": "render", "primary": 3', "not valid JSON"),
    ]
    for k, (raw, needle) in enumerate(cases):
        errors = page.evaluate("() => window.synxraySim.errors")
        page.evaluate("(t) => window.synxraySim.sendRaw(t)", raw)
        page.wait_for_function(f"() => window.synxraySim.errors > {errors}", timeout=WAIT_MS)
        assert page.is_visible("#error") and needle in page.text_content("#error")
        angle = 20 + k
        page.locator('input[type=range][name="primary"]').fill(str(angle))
        _wait_pose(page, "primary", angle)
        page.wait_for_selector("#error", state="hidden", timeout=WAIT_MS)
    # a message over the transport cap closes the socket; the page says so, reconnects with the
    # view it had, and renders on
    old_ws = page.evaluate_handle("() => window.synxraySim.ws")
    page.evaluate("() => window.synxraySim.sendRaw('x'.repeat((1 << 20) + 10))")
    page.wait_for_function("() => document.getElementById('error').textContent.includes('too large')", timeout=WAIT_MS)
    page.wait_for_function(
        "(old) => window.synxraySim.ws !== old && window.synxraySim.ws.readyState === 1", arg=old_ws, timeout=WAIT_MS
    )
    assert page.input_value('input[type=number][name="primary"]') == str(20 + len(cases) - 1)
    page.locator('input[type=range][name="primary"]').fill("55")
    _wait_pose(page, "primary", 55)
    page.click("#reset")
    _wait_pose(page, "primary", 0)


def test_orbit_shows_frame_rate_and_render_time(page):
    start = page.evaluate("() => window.synxraySim.frames")
    page.click("#orbit")
    t0 = time.monotonic()
    page.wait_for_function(f"() => window.synxraySim.frames >= {start + 8}", timeout=WAIT_MS)
    page.click("#orbit")
    frames = page.evaluate("() => window.synxraySim.frames") - start
    fps = float(page.text_content("#fps"))
    assert fps > 0 and frames / (time.monotonic() - t0) > 0
    assert float(page.text_content("#render-ms").split()[0]) > 0
    assert float(page.text_content("#latency-ms")) > 0
    assert page.evaluate("() => window.synxraySim.last.header.geometry.primary") != 0.0
