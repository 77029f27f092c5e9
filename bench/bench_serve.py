"""``synxray serve`` end to end: frames per second delivered to a headless Chromium, and slider-to-frame latency.

Run with (needs Debian's ``chromium``, see ``.ci/run``; the chest CT from ``synxray fetch-example chest-ct-dicom``)::

    python -m pytest bench/bench_serve.py --benchmark-columns=median,min,max,rounds

256 x 256 detector, cone beam SID 750 / SDD 1200 mm, the server's default pitch (the volume fills the
detector), PNG frames, backend ``auto`` (Numba on this CPU).  Volumes: the head phantom at 256^3 (1 mm
voxels) and the chest CT resampled linearly to 256^3 (``ap`` view).  Server and browser run on this
machine and share its cores, as they would on a laptop.

- ``test_fps``: the page's Orbit button (every frame received asks for the next pose, two requests in
  flight) runs for ``FRAMES`` frames; a round is the wall time until the last one is shown.
  ``extra_info["fps"] = FRAMES / median``.
- ``test_latency``: a round moves the LAO/RAO slider (Playwright ``fill``) and waits until the page
  shows the frame of that pose; the median is the slider-to-frame latency seen from outside the page
  (it includes Playwright's round trips).  ``extra_info["page_latency_ms"]`` is the median the page
  itself measured (request sent to frame decoded).
"""

import statistics

import numpy as np
import pytest

from synxray.serve.app import serve_in_thread
from synxray.serve.simulator import Simulator
from tests.test_serve_browser import FLAGS, chromium_path

FRAMES = 30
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
    if name == "phantom":
        from synxray.io import phantom_volume

        return phantom_volume(256)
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


@pytest.fixture(scope="module", params=["phantom", "chest"])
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


def _orbit(pg):
    start = pg.evaluate("() => window.synxraySim.frames")
    pg.click("#orbit")
    pg.wait_for_function(f"() => window.synxraySim.frames >= {start + FRAMES}", timeout=WAIT_MS, polling=5)
    pg.click("#orbit")
    # let the one or two frames still in flight arrive so the next round starts idle
    pg.wait_for_timeout(300)


def test_fps(benchmark, page):
    pg, label, sim = page
    benchmark.group = f"serve: fps delivered to Chromium, 256^2 ({label})"
    _orbit(pg)  # warm up both paths
    benchmark.pedantic(_orbit, args=(pg,), rounds=3, iterations=1, warmup_rounds=0)
    # the wait after each orbit is not part of the frames' time
    benchmark.extra_info["fps"] = FRAMES / (benchmark.stats.stats.median - 0.3)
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
        pg.wait_for_function(f"() => window.synxraySim.last.header.geometry.primary === {a!r}", timeout=WAIT_MS,
                             polling=2)
        lat.append(pg.evaluate("() => window.synxraySim.lastLatency"))

    move()
    lat.clear()
    benchmark.pedantic(move, rounds=15, iterations=1, warmup_rounds=0)
    benchmark.extra_info["page_latency_ms"] = statistics.median(lat)
    benchmark.extra_info["backend"] = sim.backend
