"""The device-resident path (issue 24, item 2): no per-frame host transfer on CUDA, checked without a GPU.

Every projector decides between its host path and its device path by one call,
:func:`synxray._shared.devices.is_cpu`.  These tests replace it by ``False`` and
run the CUDA branches on Warp's CPU device (one launch, atomics, results kept
in Warp arrays and viewed by torch), while a spy records every call in the
library (``synxray/``, ``kernels/``, ``sr/``) that would move data between host
and device on CUDA:

* device to host: ``warp.array.numpy``, ``np.asarray`` of a Warp array (its
  ``__array_interface__``, which a CUDA array lacks: there it raises),
  ``warp.copy``, ``torch.Tensor.cpu`` and ``torch.Tensor.numpy`` (a CUDA
  tensor has no ``numpy()``);
* host reads (a device synchronisation each): ``Tensor.item``, ``tolist``,
  ``float()``, ``int()``, ``bool()`` of a tensor;
* host to device: a Warp array made from host data, ``torch.from_numpy``,
  ``torch.as_tensor``/``torch.tensor`` of host data.

After a warm-up (the first views build levels, extents, counts and scratch
arrays once), the views of a resident projector must make no device-to-host
transfer and no host read; their uploads are the small per-view tables listed
in docs/cuda.md ("What stays on the device"), bounded here by formula.  The
documented exceptions are asserted as such: the physics detector's input
checks (host reads in ``synxray/physics/detector.py``) and its host-made rays
(``synxray/carm/rays.py``, being replaced by rays made in the kernel), the
needle chord (computed on the host), one copy of each finished dataset view to
the host (it is written to a file), and one read per logging interval in
training.  ``Tensor.to`` is not recorded: on the CPU device it cannot tell a
copy to the host from a move to the projector's device.

The CUDA branches run here for the first time anywhere, so each one's image
is also compared with the host path's.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch
import warp

from synxray._shared import cache, devices
from synxray._shared.cache import CountCache

ROOT = Path(__file__).resolve().parents[2]
LIBRARY = tuple(str(ROOT / d) + "/" for d in ("synxray", "kernels", "sr"))

D2H = {"wp.array.numpy", "np.asarray(wp.array)", "wp.copy", "Tensor.cpu", "Tensor.numpy"}
READ = {"Tensor.item", "Tensor.tolist", "Tensor.__float__", "Tensor.__int__", "Tensor.__bool__"}
H2D = {"wp.array(host)", "torch.from_numpy", "torch.as_tensor(host)", "torch.tensor(host)"}


class Event(NamedTuple):
    kind: str
    nbytes: int
    where: str  # path:line relative to the repository
    func: str

    def __repr__(self):
        return f"{self.kind} {self.nbytes} B at {self.where} ({self.func})"


class Spy:
    """Records host transfers made from library frames while ``on``."""

    def __init__(self):
        self.events: list[Event] = []
        self.on = False

    def record(self, kind, nbytes, depth=2):
        if not self.on:
            return
        f = sys._getframe(depth)
        if not f.f_code.co_filename.startswith(LIBRARY):
            return  # Warp's, torch's or the test's own call
        where = f"{Path(f.f_code.co_filename).relative_to(ROOT)}:{f.f_lineno}"
        self.events.append(Event(kind, int(nbytes), where, f.f_code.co_name))

    def frame(self, fn):
        """Events of ``fn()`` alone."""
        self.events, self.on = [], True
        try:
            out = fn()
        finally:
            self.on = False
        return out, list(self.events)


def _kinds(events, kinds):
    return [e for e in events if e.kind in kinds]


def _wp_nbytes(a):
    try:
        return int(a.capacity)
    except Exception:  # noqa: BLE001 - an unallocated array
        return 0


@pytest.fixture
def spy(monkeypatch):
    s = Spy()
    wa = warp.array

    orig_numpy = wa.numpy

    def numpy(self, *a, **k):
        s.record("wp.array.numpy", _wp_nbytes(self))
        return orig_numpy(self, *a, **k)

    monkeypatch.setattr(wa, "numpy", numpy)
    orig_iface = wa.__array_interface__

    def iface(self):
        s.record("np.asarray(wp.array)", _wp_nbytes(self))
        return orig_iface.fget(self)

    monkeypatch.setattr(wa, "__array_interface__", property(iface))
    orig_init = wa.__init__

    def init(self, data=None, *a, **k):
        if data is not None and not isinstance(data, wa) and isinstance(data, (np.ndarray, list, tuple)):
            s.record("wp.array(host)", np.asarray(data).nbytes)
        return orig_init(self, data, *a, **k)

    monkeypatch.setattr(wa, "__init__", init)
    orig_copy = warp.copy

    def copy(dest, src, *a, **k):
        s.record("wp.copy", _wp_nbytes(src))
        return orig_copy(dest, src, *a, **k)

    monkeypatch.setattr(warp, "copy", copy)
    T = torch.Tensor
    for name, kind in (
        ("cpu", "Tensor.cpu"),
        ("numpy", "Tensor.numpy"),
        ("item", "Tensor.item"),
        ("tolist", "Tensor.tolist"),
        ("__float__", "Tensor.__float__"),
        ("__int__", "Tensor.__int__"),
        ("__bool__", "Tensor.__bool__"),
    ):
        orig = getattr(T, name)

        def wrapper(self, *a, _orig=orig, _kind=kind, **k):
            s.record(_kind, self.element_size() * self.numel())
            return _orig(self, *a, **k)

        monkeypatch.setattr(T, name, wrapper)
    for mod, name, kind in (
        (torch, "from_numpy", "torch.from_numpy"),
        (torch, "as_tensor", "torch.as_tensor(host)"),
        (torch, "tensor", "torch.tensor(host)"),
    ):
        orig = getattr(mod, name)

        def wrapper(data, *a, _orig=orig, _kind=kind, **k):
            if isinstance(data, np.ndarray):
                s.record(_kind, data.nbytes)
            return _orig(data, *a, **k)

        monkeypatch.setattr(mod, name, wrapper)
    return s


@pytest.fixture
def device_path(monkeypatch):
    """Projectors built from here on take their CUDA branches, on Warp's CPU device."""
    from synxray.parallel import projector as pp

    monkeypatch.setattr(devices, "is_cpu", lambda device: False)
    own = CountCache()  # a cache of this test's own (the parallel and the C-arm projectors share it)
    monkeypatch.setattr(pp, "COUNT_CACHE", own)
    monkeypatch.setattr(cache, "COUNT_CACHE", own)


def _phantom(n=12):
    z, y, x = np.mgrid[:n, :n, :n]
    c = (n - 1) / 2
    r = np.sqrt((z - c) ** 2 + (y - c) ** 2 + (x - c) ** 2)
    gray = np.where(r < 0.45 * n, 140, 20).astype(np.uint8)
    gray[r < 0.2 * n] = 230
    return gray


def _hu(n=12):
    g = _phantom(n).astype(np.float32)
    return (g - 20.0) * 8.0 - 1000.0  # air outside, tissue and a bone core


def _no_transfer(events, what):
    bad = _kinds(events, D2H | READ)
    assert bad == [], f"{what}: host transfers after warm-up: {bad}"


# -- parallel projector ------------------------------------------------------------------------------

MODES = [
    dict(),
    dict(cache_counts=False),
    dict(splat="bilinear"),
    dict(accumulate="fixed"),
    dict(accumulate="fixed", splat="bilinear", supersample=2),
    dict(accumulate="float64", supersample=2),
]


@pytest.mark.parametrize("mode", MODES, ids=lambda m: "-".join(f"{k}={v}" for k, v in m.items()) or "default")
def test_parallel_views_stay_on_device(spy, device_path, monkeypatch, mode):
    import synxray

    vol = _phantom()
    proj = synxray.Projector(vol, backend="warp", device="cpu", threads=1, **mode)
    assert proj._cpu is False  # the CUDA branch
    a, b = (20.0, -10.0), (45.0, 5.0)
    proj.render(a)
    proj.render(a)  # warm-up: the second pass finds the non-air extents once (a one-time copy of n * h * 8 bytes)
    for what, fn in (
        ("render, counts cached", lambda: proj.render(a)),
        ("render, new angles", lambda: proj.render(b)),
        ("sweep", lambda: proj.sweep([a, b, (0.0, 90.0)])),
        ("project", lambda: proj.project(b)),
    ):
        out, ev = spy.frame(fn)
        _no_transfer(ev, what)
        up = _kinds(ev, H2D)
        s = proj.supersample
        # only the sub-voxel offset tables of the general kernels: 2 x 8 s^3 bytes per slab of 64 along the rays
        slabs = -(-max(vol.shape) // 64)
        views = 3 if what == "sweep" else 1
        assert sum(e.nbytes for e in up) <= views * slabs * 16 * s**3, f"{what}: uploads {up}"
    # the CUDA branch gives the host path's image (fixed point: bit for bit)
    monkeypatch.setattr(devices, "is_cpu", lambda device: True)
    host = synxray.Projector(vol, backend="warp", device="cpu", threads=1, **mode)
    assert host._cpu is True
    want = host.render(b).numpy()
    got = proj.render(b).numpy()
    if mode.get("accumulate") == "fixed":
        assert np.array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * float(want.max()))
    assert want.max() > 0


def test_spy_sees_a_host_copy(spy, device_path, monkeypatch):
    """The spy is not blind: a host copy of a view, made from library code, is recorded (and the CPU path's
    per-view NumPy views of its accumulators are what it counts on the host path)."""
    import synxray

    proj = synxray.Projector(_phantom(), backend="warp", device="cpu", threads=1)
    proj.render((0.0, 0.0))
    _, ev = spy.frame(lambda: proj._S.numpy())
    assert ev == []  # the test's own call is not the library's
    monkeypatch.setattr(devices, "is_cpu", lambda device: True)
    host = synxray.Projector(_phantom(), backend="warp", device="cpu", threads=1)
    host.render((0.0, 0.0))
    host.render((0.0, 0.0))
    _, ev = spy.frame(lambda: host.render((10.0, 0.0)))
    assert any(e.kind == "wp.array.numpy" and e.where.startswith("synxray/parallel/projector.py") for e in ev), ev


# -- C-arm ------------------------------------------------------------------------------------------


def _geoms(det=(10, 12)):
    from synxray.carm import Geometry

    return [
        Geometry(detector_shape=det, pixel_pitch=(1.6, 1.6), primary=p, secondary=s, sid=60.0, sdd=100.0)
        for p, s in ((0.0, 0.0), (30.0, -10.0), (75.0, 15.0))
    ]


def _table_bound(proj, g, cold=True):
    """Upload bytes of one splat view: the three vec3d axis tables (24 B a row) of the crop, and for the counts
    of a new geometry those of the whole box (exact counts) or the closed-form counts and the band's mask (two
    float32 accumulators) and its tiles' tables (counts="box", synxray.carm.counts)."""
    sub = proj.supersample_for(g)
    rows = lambda shape: sum(int(n) * int(s) for n, s in zip(shape, sub))  # noqa: E731
    counts = 24 * rows(proj.shape)
    if getattr(proj, "counts", None) == "box":
        counts += 2 * 4 * proj.renderer.k.accumulator_size(g.detector_shape) + 24 * rows(proj.shape) * 4
    return 24 * rows(proj.crop_shape) + (counts if cold else 0)


CARM = [
    dict(model="lut"),
    dict(model="lut", splat="nearest"),
    dict(model="attenuation", method="splat"),
    dict(model="attenuation"),
]


@pytest.mark.parametrize("kw", CARM, ids=lambda k: "-".join(str(v) for v in k.values()))
def test_carm_views_stay_on_device(spy, device_path, monkeypatch, kw):
    from synxray.carm import CarmProjector
    from synxray.carm.rays import RayProjector

    # RayProjector picks its own branch from the Warp device: on the CPU device both branches keep the result, so
    # the request itself is checked (without on_device=True a CUDA result is copied to the host)
    asked = []
    sweep = RayProjector.sweep
    monkeypatch.setattr(
        RayProjector, "sweep", lambda self, g, **k: (asked.append(k.get("on_device")), sweep(self, g, **k))[1]
    )
    hu = _hu()
    proj = CarmProjector(hu, device="cpu", threads=1, lod=0, **kw)
    assert proj.method != "splat" or proj.renderer.backend.is_cpu is False
    g0, g1, g2 = _geoms()
    proj.render(g0)
    proj.render(g0)
    for what, fn, views in (
        ("render", lambda: proj.render(g0), [g0]),
        ("new pose", lambda: proj.render(g1), [g1]),
        ("sweep", lambda: proj.sweep([g0, g1, g2]), [g0, g1, g2]),
    ):
        out, ev = spy.frame(fn)
        _no_transfer(ev, f"{kw} {what}")
        up = sum(e.nbytes for e in _kinds(ev, H2D))
        if proj.method != "splat":
            assert up <= 144 * len(views), f"{what}: pose tables are 6 x 3 float64 a view, got {ev}"
        else:
            assert up <= sum(_table_bound(proj, g) for g in views), f"{what}: {ev}"
        assert out.image.device.type == "cpu" and torch.isfinite(out.image).all()
    assert asked == ([True] * 5 if proj.method != "splat" else []), asked
    # the CUDA branch gives the host path's image
    monkeypatch.setattr(devices, "is_cpu", lambda device: True)
    host = CarmProjector(hu, device="cpu", threads=2, lod=0, **kw)
    assert host.method != "splat" or host.renderer.backend.is_cpu is True
    host_img = host.render(g1).image
    np.testing.assert_allclose(proj.render(g1).image.numpy(), host_img.numpy(), rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize(
    "kw",
    [dict(model="lut"), dict(model="attenuation", method="splat"), dict(model="attenuation")],
    ids=["lut", "attenuation-splat", "attenuation-ray"],
)
def test_carm_levels_and_preview_stay_on_device(spy, device_path, kw):
    from synxray.carm import CarmProjector

    proj = CarmProjector(_hu(16), device="cpu", threads=1, lod=1, **kw)
    g0, g1, _ = _geoms((12, 12))
    proj.render(g0)  # builds level 1 (host reduction, one upload)
    proj.render(g0)
    _, ev = spy.frame(lambda: proj.render(g1))
    _no_transfer(ev, f"{kw} level 1")
    assert all(e.nbytes < 8 * 8**3 for e in _kinds(ev, H2D)), f"a level is uploaded per view: {ev}"
    proj.preview(g0, budget_s=10.0)
    proj.preview(g0, budget_s=10.0)
    _, ev = spy.frame(lambda: proj.preview(g1, budget_s=10.0))
    _no_transfer(ev, f"{kw} preview")


@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_needle_is_one_upload_a_view(spy, device_path, model):
    from synxray.carm import CarmProjector, Needle

    proj = CarmProjector(_hu(), model=model, device="cpu", threads=1, lod=0)
    g0, g1, _ = _geoms()
    needle = Needle(hub=(1.0, 2.0, 1.0), tip=(8.0, 8.0, 9.0), radius=1.0, mu=0.5)
    ref = proj.render(g1)
    proj.render(g0, needle=needle)
    out, ev = spy.frame(lambda: proj.render(g1, needle=needle))
    _no_transfer(ev, f"{model} with a needle")
    H, W = g1.detector_shape
    chord = [e for e in _kinds(ev, H2D) if e.nbytes == 4 * H * W]
    assert len(chord) == 1, ev  # the host-made chord, once
    assert not torch.equal(out.image, ref.image)  # the needle is in the image


def test_physics_views_stay_on_device(spy, device_path):
    from synxray.carm import CarmProjector
    from synxray.physics import Spectrum

    spec = Spectrum.monochromatic(60.0, fluence=1e6)
    proj = CarmProjector(
        _hu(), model="physics", device="cpu", threads=1, lod=0, spectrum=spec, noise=True, seed=3, blur=0.7
    )
    g0, g1, g2 = _geoms()
    proj.render(g0)
    out, ev = spy.frame(lambda: proj.sweep([g1, g2]))
    H, W = g1.detector_shape
    # documented: the rays are host tensors (synxray.carm.rays.geometry_rays) handed to the kernel as NumPy
    host_rays = [e for e in ev if e.kind == "Tensor.numpy" and e.func == "path_lengths"]
    assert [e.nbytes for e in host_rays] == [2 * 24 * H * W] * 2, ev
    d2h = [e for e in _kinds(ev, D2H) if e not in host_rays]
    assert d2h == [], d2h  # the path lengths and the detector pipeline stay on the device
    # documented: the detector's input checks read a flag each (synxray/physics/detector.py)
    reads = _kinds(ev, READ)
    assert all(e.where.startswith("synxray/physics/detector.py") for e in reads), reads
    assert len(reads) <= 2 * 8, reads
    rays = [e for e in _kinds(ev, H2D) if e.nbytes == 2 * 24 * H * W]  # origins and directions of both views
    assert len(rays) == 2 and all(e.where.startswith("kernels/material_warp.py") for e in rays), ev
    small = [e for e in _kinds(ev, H2D) if e not in rays]
    assert sum(e.nbytes for e in small) <= 2 * 4096, small  # mass attenuation (M x E) and weights per view
    assert out.path_lengths.shape == (2, len(out.materials), H, W)


def test_pose_gradients_stay_on_device(spy):
    from synxray.carm.pose import Pose, render
    from synxray.carm.rays import RayProjector

    hu = _hu()
    proj = RayProjector(hu, device="cpu", threads=1)
    g = _geoms()[1]
    mu = torch.from_numpy(proj.mu_host.copy()).requires_grad_(True)

    def step():
        pose = Pose.from_geometry(g, proj.shape, proj.spacing, requires_grad=True)
        img = render(proj, pose, mu=mu)
        img.sum().backward()
        return img, pose

    step()
    (img, pose), ev = spy.frame(step)
    # documented (synxray/carm/rays.py, not this audit's to change): check_pose_values reads each pose value on
    # the host, a few bytes and a synchronisation each
    checks = [e for e in _kinds(ev, D2H | READ) if e.func == "check_pose_values"]
    assert checks and all(e.nbytes <= 24 for e in checks), checks
    assert [e for e in _kinds(ev, D2H | READ) if e not in checks] == [], ev  # rays, integrals, gradients: none
    assert torch.isfinite(pose.primary.grad) and mu.grad is not None and float(mu.grad.abs().sum()) > 0
    # the values match the resident-volume path
    np.testing.assert_allclose(
        img.detach().numpy(), render(proj, Pose.from_geometry(g, proj.shape, proj.spacing)).numpy(), rtol=1e-5
    )


# -- dataset views and training -----------------------------------------------------------------------


def test_dataset_physics_views_copy_each_view_once(spy, device_path):
    from synxray.carm.physics import PhysicsProjector
    from synxray.datasets.generate import physics_views
    from synxray.physics import Spectrum

    proj = PhysicsProjector(
        _hu(),
        (1.0, 1.0, 1.0),
        spectrum=Spectrum.monochromatic(60.0, fluence=1e6),
        look="fluoroscopy",
        window=(0.0, 3.0),
        device="cpu",
        threads=1,
    )
    physics_views(proj, [(0.0, 0.0)], [0], 12, 1.0)
    out, ev = spy.frame(lambda: physics_views(proj, [(0.0, 0.0), (30.0, 10.0)], [1, 2], 12, 1.0))
    d2h = [e for e in _kinds(ev, D2H) if e.where.startswith("synxray/datasets/")]
    # one copy to the host per view (a CUDA tensor needs .cpu() before .numpy())
    assert [e.kind for e in d2h] == ["Tensor.cpu", "Tensor.numpy"] * 2, d2h
    assert all(e.nbytes == 4 * 12 * 12 for e in d2h)
    assert out.shape == (2, 12, 12) and out.dtype == np.uint8


def test_training_reads_losses_once_per_log_interval(spy, tmp_path):
    from synxray.sr.train import Trainer
    from tests.sr.test_sr_train import _cfg, _sets

    cfg = _cfg(tmp_path, epochs=1, log_every=3, warmup_epochs=0, checkpoint_every=None)
    sets = _sets()
    sets["val"] = None
    tr = Trainer(cfg, sets)
    assert len(tr._batches(0)) == 3
    _, ev = spy.frame(tr.fit)
    steps = [
        e
        for e in ev
        if e.where.startswith("sr/train.py") and e.func in ("fit", "train_step", "_step", "flush", "_floats")
    ]
    reads = _kinds(steps, READ | D2H)
    assert [e.kind for e in reads] == ["Tensor.tolist"], reads  # three steps, one interval: one read
    assert [s for s, _ in tr.step_losses] == [1, 2, 3]
    assert all(isinstance(v, float) and np.isfinite(v) for _, v in tr.step_losses)
    res = tr.train_step(tr._to_device(torch.utils.data.default_collate([tr.train_set[0], tr.train_set[1]])), 1)
    assert isinstance(res["loss"], float) and set(res) == set(tr.loss_names) | {"loss", "critic"}
