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

Scripted WebSocket client on the real chest CT at native resolution (``python bench/bench_serve.py --ws``)
---------------------------------------------------------------------------------------------------------
Starts ``synxray serve ~/.cache/synxray/chest-ct-dicom --view ap --port 0`` (the command line a user
types: native 512 x 470 x 512 voxels, every server default: ``lut`` with the area splat, 256^2, 35 ms
frame budget, backend ``auto``), connects one WebSocket and drags the pose: a 256^2 request every
1/60 s for 4 s (LAO/RAO +0.25 degree per request), first for ``attenuation`` then for ``lut``, each
model dragged twice (the first drag builds the levels and compiles their kernels: "cold"; the second
is "warm").  Per drag: frames per second delivered while the requests were being sent, their detector
size and level, the median latency (frame arrival minus the send time of the request it answers), and
the time from the last request to its final frame; the final frame is then checked pixel for pixel
against its own ``synxray carm`` command line (run from its header's geometry).  ``--inproc`` adds
``render_carm`` at its defaults (one new 256^2 pose, both models; and a resident ``CarmProjector`` at
its defaults) and ``physics`` previews per second; ``--browser`` adds the real page in headless
Chromium on the same server: the Orbit button for ``--browser-s`` seconds (frames per second and
latency as the page measures them) and the page screenshot (``--screenshot docs/serve.png``).

"""

import json
import os
import statistics
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # python bench/bench_serve.py

from synxray.serve.app import serve_in_thread
from synxray.serve.simulator import Simulator
from tests.serve.test_serve_browser import FLAGS, chromium_path

FRAMES = 20
WAIT_MS = 120000


def _chest256():
    from scipy.ndimage import zoom

    import synxray
    from synxray.ct.volume import Volume, hu_to_gray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    hu = zoom(vol.hu, [256 / n for n in vol.hu.shape], order=1).astype(np.float32)
    sp = tuple(s * n / 256 for s, n in zip(vol.spacing, vol.hu.shape))
    return Volume(gray=hu_to_gray(hu), hu=hu, spacing=sp, meta={"path": "chest-ct-dicom (256^3)"})


def _volume(name):
    from synxray.ct.load import phantom_volume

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


# -- scripted WebSocket client on the real chest CT at native resolution (python bench/bench_serve.py --ws) --------


def start_server(args, timeout_s=300.0):
    """Start ``synxray serve`` (``args`` after ``serve``) on a free port; returns ``(process, address, ready_s)``."""
    import re
    import subprocess
    import sys

    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "synxray.cli", "serve", *args, "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    while time.monotonic() - t0 < timeout_s:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError("synxray serve exited:\n" + "".join(lines))
        lines.append(line)
        m = re.search(r"open http://([^/]+)/", line)
        if m:
            return proc, m.group(1), time.monotonic() - t0
    proc.kill()
    raise TimeoutError("synxray serve did not start:\n" + "".join(lines))


def drag(addr, model, seconds=4.0, hz=60.0, start_angle=0.0, step_deg=0.25, final_timeout_s=120.0):
    """Drag the pose over one WebSocket: a request every ``1 / hz`` s for ``seconds``; returns the measurements
    and the final frame of the last request (header, image bytes)."""
    import threading

    from websockets.sync.client import connect

    from synxray.serve.simulator import decode_frame

    sent, frames = {}, []
    n = int(round(seconds * hz))
    with connect(f"ws://{addr}/ws", open_timeout=60, max_size=1 << 26) as ws:
        json.loads(ws.recv(timeout=60))  # hello
        done = threading.Event()

        def receive():
            while not done.is_set():
                try:
                    msg = ws.recv(timeout=final_timeout_s)
                except TimeoutError:
                    return
                t = time.monotonic()
                if isinstance(msg, bytes):
                    h, data = decode_frame(msg)
                    frames.append((t, h, data))
                    if h["id"] == n and h["stage"] == "final":
                        done.set()
                else:
                    frames.append((t, json.loads(msg), None))

        rx = threading.Thread(target=receive, daemon=True)
        rx.start()
        t0 = time.monotonic()
        for i in range(1, n + 1):
            delay = t0 + (i - 1) / hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sent[i] = time.monotonic()
            ws.send(json.dumps({"id": i, "model": model, "primary": start_angle + step_deg * i}))
        t_last = sent[n]
        rx.join(final_timeout_s)
        done.set()
    errors = [h for _, h, d in frames if d is None and h.get("type") == "error"]
    imgs = [(t, h, d) for t, h, d in frames if d is not None]
    during = [(t, h) for t, h, _ in imgs if t <= t_last]
    span = t_last - sent[1]
    lat = [1e3 * (t - sent[h["id"]]) for t, h in during]
    final = [(t, h, d) for t, h, d in imgs if h["id"] == n and h["stage"] == "final"]
    sizes = sorted({f"{h['geometry']['detector_shape'][0]}x{h['geometry']['detector_shape'][1]}" for _, h in during})
    res = {
        "model": model,
        "requests": n,
        "span_s": round(span, 3),
        "frames_during": len(during),
        "fps_during": round(len(during) / span, 1) if span > 0 else None,
        "stages_during": {s: sum(h["stage"] == s for _, h in during) for s in ("preview", "final")},
        "levels_during": {str(L): sum(h["lod"] == L for _, h in during) for L in sorted({h["lod"] for _, h in during})},
        "sizes_during": {
            s: sum(f"{h['geometry']['detector_shape'][0]}x{h['geometry']['detector_shape'][1]}" == s for _, h in during)
            for s in sizes
        },
        "min_side_during": min((min(h["geometry"]["detector_shape"]) for _, h in during), default=None),
        "latency_ms_median": round(statistics.median(lat), 1) if lat else None,
        "latency_ms_p90": round(float(np.percentile(lat, 90)), 1) if lat else None,
        "render_ms_median": round(statistics.median(h["render_ms"] for _, h in during), 1) if during else None,
        "frames_total": len(imgs),
        "errors": [e.get("message") for e in errors][:3],
        # per frame: arrival (s after the first request), request id, stage, level, side, render ms
        "timeline": [
            [round(t - sent[1], 3), h["id"], h["stage"], h["lod"], h["geometry"]["detector_shape"][0], h["render_ms"]]
            for t, h, _ in imgs
        ],
    }
    if final:
        t, h, d = final[0]
        res.update(
            final_s=round(t - t_last, 3),
            final_lod=h["lod"],
            final_render_ms=h["render_ms"],
            final_shape=h["geometry"]["detector_shape"],
        )
        return res, (h, d)
    res["final_s"] = None
    return res, None


def check_final(header, data, workdir):
    """Run the frame's ``synxray carm`` command line on its geometry; True when the PNGs are pixel-identical."""
    import io
    import shlex
    import subprocess
    import sys

    from PIL import Image

    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "geometry.json"), "w") as f:
        json.dump(header["geometry"], f)
    cmd = shlex.split(header["command"])
    t = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "synxray.cli", *cmd[1:]], cwd=workdir, capture_output=True, text=True, timeout=600
    )
    if r.returncode != 0:
        return {"equal": False, "error": r.stderr.strip()[-300:]}
    a = np.asarray(Image.open(io.BytesIO(data)))
    b = np.asarray(Image.open(os.path.join(workdir, "view.png")))
    return {
        "equal": bool(a.shape == b.shape and np.array_equal(a, b)),
        "carm_s": round(time.monotonic() - t, 1),
        "max_abs_diff": int(np.abs(a.astype(int) - b.astype(int)).max()) if a.shape == b.shape else None,
        "command": header["command"],
    }


def inproc(path, seconds=5.0):
    """``render_carm`` at its defaults on one new 256^2 pose (both models), a resident ``CarmProjector`` at its
    defaults, and ``physics`` previews per second (``CarmProjector.preview`` at its default budget)."""
    import synxray
    from synxray.carm.geometry import Geometry
    from synxray.carm.projector import CarmProjector, render_carm
    from synxray.serve.simulator import default_pitch

    vol = synxray.load_ct(path, view="ap")
    p = round(default_pitch(vol.hu.shape, vol.spacing, 256, 750.0, 1200.0), 3)
    g = Geometry(detector_shape=(256, 256), pixel_pitch=(p, p), sid=750.0, sdd=1200.0)
    out = {"pitch": p, "shape": list(vol.hu.shape)}
    for model in ("attenuation", "lut"):
        render_carm(vol, g.with_pose(-11.0, 4.0), model=model)  # compile
        t = time.perf_counter()
        render_carm(vol, g.with_pose(23.0, -7.0), model=model)
        out[f"render_carm_{model}_s"] = round(time.perf_counter() - t, 3)
        t = time.perf_counter()
        proj = CarmProjector(vol, model=model)
        out[f"projector_{model}_build_s"] = round(time.perf_counter() - t, 3)
        proj.render(g.with_pose(-11.0, 4.0))
        ts = []
        for k in range(3):
            t = time.perf_counter()
            proj.render(g.with_pose(31.0 + 7 * k, 5.0))  # a new pose each time
            ts.append(time.perf_counter() - t)
        out[f"resident_{model}_new_pose_s"] = round(statistics.median(ts), 3)
        out[f"resident_{model}_level"] = proj.level_for(g)
        del proj
    t = time.perf_counter()
    phys = CarmProjector(vol, model="physics")
    out["physics_build_s"] = round(time.perf_counter() - t, 2)
    for k in range(12):  # warm: the levels are built and the timing ladder settles
        phys.preview(g.with_pose(-20.0 + k, 0.0))
    t0 = time.perf_counter()
    k, levels, sizes = 0, {}, {}
    while time.perf_counter() - t0 < seconds:
        pv = phys.preview(g.with_pose(0.5 * k, 2.0))
        levels[pv.level] = levels.get(pv.level, 0) + 1
        s = "x".join(map(str, pv.geometry.detector_shape))
        sizes[s] = sizes.get(s, 0) + 1
        k += 1
    out["physics_previews_per_s"] = round(k / (time.perf_counter() - t0), 1)
    out["physics_preview_levels"] = {str(a): b for a, b in sorted(levels.items())}
    out["physics_preview_sizes"] = sizes
    t = time.perf_counter()
    phys.render(g.with_pose(13.0, 3.0))
    out["physics_final_s"] = round(time.perf_counter() - t, 2)
    return out


_HAND = """(hz) => {
  const sim = window.synxraySim, el = document.querySelector('input[type=range][name="primary"]');
  sim.benchLat = [];
  const lat = document.getElementById("latency-ms");
  sim.benchObs = new MutationObserver(() => sim.benchLat.push(Number(lat.textContent)));
  sim.benchObs.observe(lat, { childList: true, characterData: true, subtree: true });
  sim.benchStart = performance.now();
  sim.benchTimer = setInterval(() => {  // a hand on the slider: an input event every 1/hz s
    let a = Number(el.value) + 0.25;
    if (a > 180) a -= 360;
    el.value = String(a);
    el.dispatchEvent(new Event("input", { bubbles: true }));
  }, 1000 / hz);
}"""
_HAND_STOP = """() => {
  const sim = window.synxraySim;
  clearInterval(sim.benchTimer);
  sim.benchObs.disconnect();
  const t = sim.frameTimes.filter((x) => x >= sim.benchStart);
  return { frames: t.length, span: (performance.now() - sim.benchStart) / 1000, lat: sim.benchLat,
           stage: document.getElementById("stage").textContent };
}"""


def browser_run(addr, seconds, screenshot=None, models=("lut", "attenuation")):
    """The real page in headless Chromium, per model: the Orbit button for ``seconds`` (each frame shown asks for
    the next pose) and a hand on the LAO/RAO slider (an input event every 1/60 s for ``seconds``, twice: cold,
    warm); frames per second from the page's display times, latency as the page measures it (input event to
    the frame decoded and shown), the page's own readout; the screenshot during the warm drag of the first model."""
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        return {"skipped": "no chromium"}
    out = {}
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=FLAGS)
        pg = b.new_page(viewport={"width": 1150, "height": 900})
        pg.goto(f"http://{addr}/")
        pg.wait_for_function("() => window.synxraySim && window.synxraySim.frames >= 1", timeout=WAIT_MS)
        out["chromium"] = b.version
        shown = lambda: {k: pg.text_content(f"#{k}") for k in ("fps", "latency-ms", "render-ms", "stage")}  # noqa
        for model in models:
            pg.select_option('select[name="model"]', model)
            _wait(
                pg,
                f"window.synxraySim.last.header.model === '{model}' && window.synxraySim.last.header.stage === 'final'",
                180,
            )
            start = pg.evaluate("() => window.synxraySim.frames")
            pg.click("#orbit")
            time.sleep(seconds)
            page = shown()
            pg.click("#orbit")
            n = pg.evaluate("() => window.synxraySim.frames") - start
            out[f"{model}_orbit"] = {"frames": n, "fps": round(n / seconds, 2), "page_shows": page}
            _wait(pg, "window.synxraySim.last.header.stage === 'final'", 180)
            for rnd in ("cold", "warm"):
                pg.wait_for_timeout(500)
                pg.evaluate(_HAND, 60)
                time.sleep(seconds)
                page = shown()
                if screenshot and model == models[0] and rnd == "warm":
                    pg.screenshot(path=screenshot, full_page=True)
                r = pg.evaluate(_HAND_STOP)
                lat = r["lat"]
                out[f"{model}_hand_{rnd}"] = {
                    "frames": r["frames"],
                    "fps": round(r["frames"] / r["span"], 1),
                    "latency_ms_median": round(statistics.median(lat), 1) if lat else None,
                    "page_shows": page,
                }
                t0 = time.monotonic()
                _wait(pg, "window.synxraySim.last.header.stage === 'final'", 180)
                out[f"{model}_hand_{rnd}"]["final_after_stop_s"] = round(time.monotonic() - t0, 2)
                print(model, rnd, out[f"{model}_hand_{rnd}"], flush=True)
        b.close()
    return out


def main(argv=None):
    import argparse
    import subprocess
    import tempfile

    import synxray
    from bench import machine

    ap = argparse.ArgumentParser(description="scripted client on synxray serve, chest CT at native resolution")
    ap.add_argument("--ws", action="store_true", help="the scripted WebSocket drags")
    ap.add_argument("--inproc", action="store_true", help="render_carm at its defaults and physics previews")
    ap.add_argument("--browser", action="store_true", help="the page in headless Chromium (Orbit)")
    ap.add_argument("--browser-s", type=float, default=6.0)
    ap.add_argument("--screenshot", default=None)
    ap.add_argument("--models", nargs="+", default=["attenuation", "lut"])
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        help="an extra `synxray serve` argument (repeat it), e.g. --serve-arg=--budget-ms --serve-arg=25",
    )
    args = ap.parse_args(argv)
    path = str(synxray.fetch_example("chest-ct-dicom"))
    out = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "uptime_before": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
    }
    if args.ws or args.browser:
        snap = machine.snapshot()
        proc, addr, ready = start_server([path, "--view", "ap", *args.serve_arg])
        cmd = " ".join(["synxray serve", path, "--view ap", *args.serve_arg, "--port 0"])
        out["server"] = {"command": cmd, "ready_s": round(ready, 1)}
        print("server ready", out["server"], flush=True)
        try:
            if args.ws:
                for model in args.models:
                    for rnd in ("cold", "warm"):
                        res, fin = drag(addr, model, start_angle=0.0 if rnd == "cold" else 90.0)
                        if rnd == "warm" and fin is not None:
                            with tempfile.TemporaryDirectory() as tmp:
                                res["final_check"] = check_final(*fin, tmp)
                        out[f"ws_{model}_{rnd}"] = res
                        print(json.dumps(res), flush=True)
            if args.browser:
                out["browser"] = browser_run(addr, args.browser_s, args.screenshot)
                print(json.dumps(out["browser"]), flush=True)
        finally:
            proc.terminate()
            proc.wait(30)
        out["machine_serve"] = machine.since(snap)
    if args.inproc:
        snap = machine.snapshot()
        out["inproc"] = inproc(path)
        out["machine_inproc"] = machine.since(snap)
        print(json.dumps(out["inproc"]), flush=True)
    out["uptime_after"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(out["uptime_before"], "->", out["uptime_after"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
