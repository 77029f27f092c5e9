"""``synxray serve`` end to end: frames per second delivered to a headless Chromium, and slider-to-frame latency.

Run with (needs Debian's ``chromium``, see ``.ci/run``; the chest CT from ``synxray fetch-example chest-ct-dicom``)::

    python -m pytest bench/bench_serve.py --benchmark-columns=median,min,max,rounds

256 x 256 detector, cone beam SID 750 / SDD 1200 mm, the server's default pitch (the volume fills the
detector), PNG frames, backend ``auto`` (Numba on this CPU).  Volumes: the head phantom at 256^3 (1 mm
voxels) and the chest CT resampled linearly to 256^3 (``ap`` view), nearest splat (the server's
default); and, as the ceiling of everything but the projector (PNG encoding, WebSocket, decoding and
display in the page), a 64^3 phantom of 4 mm voxels that renders in a few milliseconds ("transport";
its voxels project to about 4 pixels, so the nearest splat leaves most pixels empty and the PNG frames
are somewhat larger than a filled image's).  Server and browser run on this machine and share its
cores, as they would on a laptop.

- ``test_fps``: the page's Orbit button (every frame received asks for the next pose, two requests in
  flight) runs for ``FRAMES`` frames.  ``extra_info["fps"]``: the median over 3 rounds of ``FRAMES``
  divided by the time between the display of the first and the last frame, as the page records it
  (the benchmark's own round time adds the start, the stop and 20 ms polling).
- ``test_latency``: a round moves the LAO/RAO slider (Playwright ``fill``) and waits until the page
  shows the frame of that pose.  ``extra_info["page_latency_ms"]``: the median the page measured from
  the slider's input event (the request is sent in its handler) to the frame decoded and shown; the
  benchmark's round time adds Playwright's round trips and 20 ms polling.
"""

import statistics
import time

import numpy as np
import pytest

from synxray.serve.app import serve_in_thread
from synxray.serve.simulator import Simulator
from tests.test_serve_browser import FLAGS, chromium_path

FRAMES = 20
WAIT_MS = 120000


def _chest256():
    from scipy.ndimage import zoom

    import synxray
    from synxray.io import Volume
    from synxray.volume import hu_to_gray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    hu = zoom(vol.hu, [256 / n for n in vol.hu.shape], order=1).astype(np.float32)
    sp = tuple(s * n / 256 for s, n in zip(vol.spacing, vol.hu.shape))
    return Volume(gray=hu_to_gray(hu), hu=hu, spacing=sp, meta={"path": "chest-ct-dicom (256^3)"})


def _volume(name):
    from synxray.io import phantom_volume

    if name == "phantom":
        return phantom_volume(256)
    if name == "transport":
        return phantom_volume(64, fov_mm=256.0)  # renders in a few ms: the page/transport ceiling
    return _chest256()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        pytest.skip("no Chromium installed: apt-get install chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=FLAGS)
        yield b
        b.close()


@pytest.fixture(scope="module", params=["phantom", "chest", "transport"])
def server(request):
    sim = Simulator(_volume(request.param), size=256, max_size=256, input_args=[request.param])
    sim.render(sim.defaults)  # compile before any page connects
    with serve_in_thread(sim) as addr:
        yield request.param, addr, sim


@pytest.fixture(params=["lut", "attenuation"])
def page(request, browser, server):
    name, addr, sim = server
    ctx = browser.new_context(bypass_csp=True)
    pg = ctx.new_page()
    pg.goto(f"http://{addr}/")
    pg.wait_for_function("() => window.synxraySim && window.synxraySim.frames >= 1", timeout=WAIT_MS)
    pg.select_option('select[name="model"]', request.param)
    pg.wait_for_function(f"() => window.synxraySim.last.header.model === '{request.param}'", timeout=WAIT_MS)
    yield pg, f"{name}, {request.param}", sim
    ctx.close()


def _wait(pg, condition, timeout_s=120.0):
    """Poll ``condition`` (JS expression) from Python every 20 ms: Playwright's in-page polling
    (``wait_for_function``) keeps the page's main thread busy and halved the frame rate here."""
    end = time.monotonic() + timeout_s
    while not pg.evaluate(f"() => Boolean({condition})"):
        if time.monotonic() > end:
            raise TimeoutError(f"page condition not met in {timeout_s:g} s: {condition}")
        time.sleep(0.02)


def _orbit(pg, fps):
    start = pg.evaluate("() => window.synxraySim.frames")
    pg.click("#orbit")
    _wait(pg, f"window.synxraySim.frames >= {start + FRAMES + 1}")
    pg.click("#orbit")
    # frames per second from the page's own display times of FRAMES consecutive frames
    t = pg.evaluate(f"() => window.synxraySim.frameTimes.slice(-(window.synxraySim.frames - {start}))")
    fps.append(FRAMES / ((t[FRAMES] - t[0]) / 1000.0))
    pg.wait_for_timeout(300)  # the one or two frames still in flight arrive; the next round starts idle


def test_fps(benchmark, page):
    pg, label, sim = page
    benchmark.group = f"serve: fps delivered to Chromium, 256^2 ({label})"
    fps = []
    _orbit(pg, fps)  # warm up both paths
    fps.clear()
    benchmark.pedantic(_orbit, args=(pg, fps), rounds=3, iterations=1, warmup_rounds=0)
    benchmark.extra_info["fps"] = statistics.median(fps)
    benchmark.extra_info["fps_rounds"] = fps
    benchmark.extra_info["render_ms_last"] = pg.evaluate("() => window.synxraySim.last.header.render_ms")
    benchmark.extra_info["backend"] = sim.backend


def test_latency(benchmark, page):
    pg, label, sim = page
    benchmark.group = f"serve: slider-to-frame latency, 256^2 ({label})"
    angles = iter([10.0 * (k % 2) + 0.5 * k for k in range(1000)])
    lat = []

    def move():
        a = next(angles)
        pg.locator('input[type=range][name="primary"]').fill(repr(a))
        _wait(pg, f"window.synxraySim.last.header.geometry.primary === {a!r}")
        lat.append(pg.evaluate("() => window.synxraySim.lastLatency"))

    move()
    lat.clear()
    benchmark.pedantic(move, rounds=15, iterations=1, warmup_rounds=0)
    benchmark.extra_info["page_latency_ms"] = statistics.median(lat)
    benchmark.extra_info["backend"] = sim.backend
