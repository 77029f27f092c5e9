"""The simulator behind ``synxray serve``: one CT resident in C-arm projectors, views rendered and encoded as frames.

A frame is one binary WebSocket message::

    b"SXF1" | uint32 little-endian header length | header (UTF-8 JSON) | image (PNG or JPEG)

The header carries the request id, ``stage`` (``"preview"``: a frame
rendered within the frame budget while the pose is moving, at a coarser
volume level and possibly a smaller detector; ``"final"``: the full-quality
frame, exactly what the ``command`` line writes), ``lod`` (the volume level
used, :mod:`synxray.carm.levels`), the exact geometry the image was
rendered through (``Geometry.to_dict``, what ``synxray carm --geometry``
reads), the needle end points, the display settings, the render and encode
times, and the ``synxray carm`` command line that reproduces the image.

Display (8-bit, the same arithmetic as ``synxray carm``'s PNG):
``lut``: ``v = I``; ``attenuation`` and ``physics``: ``v = p * 255 / q995(p)``
for the line integral ``p`` (bone bright; for ``physics`` the polychromatic
``-log(I / I0)``, noise included).  Then the window ``v' = (v - level + width / 2)
* 255 / width`` (skipped at the default 127.5 / 255), the optional inversion
``255 - clip(v', 0, 255)``, and ``uint8(clip(v', 0, 255))`` (fractions dropped).
"""

from __future__ import annotations

import io
import json
import shlex
import struct
import time

import numpy as np

from synxray._shared import devices
from synxray.carm.projector import CarmProjector
from synxray.carm.volume import PreparedVolume
from synxray.serve.request import Limits, ViewRequest

__all__ = ["Simulator", "encode_frame", "decode_frame", "display_image", "FRAME_MAGIC", "default_pitch"]

FRAME_MAGIC = b"SXF1"
_IDENTITY = (127.5, 255.0)


def default_pitch(shape, spacing, size: int, sid: float, sdd: float) -> float:
    """Pixel pitch (mm) at which the volume's largest half-extent ``r``, nearest the source, spans half the detector.

    ``pitch = sdd * r / (sid - r) / (size / 2)``: the volume's widest axis
    fills the detector in the poses that show it face-on.  When that axis has
    at least ``size`` voxels, the pitch is also at least one voxel's
    footprint at that near face, so the ``lut`` model's nearest splat leaves
    no empty pixels at this zoom.
    """
    r = 0.5 * max((n - 1) * s for n, s in zip(shape, spacing))
    r = max(r, 1.0)
    sid = max(sid, 2.0 * r)
    return float(sdd * r / (sid - r) / (size / 2.0))


def display_image(model: str, image, integral, level: float, width: float, invert: bool) -> np.ndarray:
    """The 8-bit display of one rendered view (module docstring), uint8 (H, W)."""
    if model == "lut":
        v = np.asarray(image, dtype=np.float32)
    else:
        p = np.asarray(integral, dtype=np.float32)
        top = float(np.percentile(p, 99.5)) or 1.0
        v = np.float32(255.0 / top) * p
    if (level, width) != _IDENTITY:
        v = (v - np.float32(level - width / 2.0)) * np.float32(255.0 / width)
    if invert:
        v = np.float32(255.0) - np.clip(v, 0.0, 255.0)
    return np.clip(v, 0, 255).astype(np.uint8)


def encode_frame(header: dict, image: bytes) -> bytes:
    """Pack a header and the encoded image into one frame message."""
    h = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return FRAME_MAGIC + struct.pack("<I", len(h)) + h + image


def decode_frame(data: bytes) -> tuple[dict, bytes]:
    """Inverse of :func:`encode_frame`: ``(header, image bytes)``."""
    if len(data) < 8 or data[:4] != FRAME_MAGIC:
        raise ValueError("not a synxray frame (bad magic)")
    (n,) = struct.unpack("<I", data[4:8])
    if 8 + n > len(data):
        raise ValueError(f"frame header of {n} bytes overruns the {len(data)}-byte message")
    return json.loads(data[8 : 8 + n].decode("utf-8")), data[8 + n :]


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float


class Simulator:
    """One CT volume resident in a C-arm projector per model, rendering :class:`ViewRequest` views.

    Not thread-safe: the server calls :meth:`render` from one worker thread only.

    Parameters
    ----------
    volume : synxray.Volume
        The CT (``gray`` for ``lut``, ``hu`` for ``attenuation``), axes (slice, row, column).
    model : {"lut", "attenuation", "physics"}
        Initial model of the page; the others are built on first use (``physics`` once per
        kVp, mAs and noise setting, the seed given to each render; the two projectors used
        last are kept).
    splat : {"auto", "area", "nearest", "bilinear"}
        Initial voxel splat (:class:`synxray.CarmProjector`).  Default ``auto``: the model's default
        method, rays for ``attenuation`` and the area splat (free of the grid artefacts of the
        thesis's ``nearest``) for ``lut``.
    budget_s : float
        Frame budget of the preview frames (:meth:`synxray.CarmProjector.preview`), seconds.
    size : int
        Initial detector pixels per side.
    max_size : int
        Largest detector size a request may ask for.
    backend, device
        As :class:`synxray.CarmProjector`; ``"auto"`` (default) is Warp on a CUDA device, else Numba.
    input_args : list of str
        The ``synxray carm`` arguments that load the same volume (input and its options), for the
        command line shown on the page.
    """

    def __init__(
        self,
        volume,
        *,
        model="lut",
        splat="auto",
        size=256,
        max_size=1024,
        backend="auto",
        device=None,
        input_args=("INPUT",),
        budget_s=0.035,
    ):
        if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= max_size:
            raise ValueError(f"size must be an int in 16..{max_size}, got {size!r}")
        if isinstance(budget_s, bool) or not isinstance(budget_s, (int, float)) or not 0.001 <= budget_s <= 10:
            raise ValueError(f"budget_s must be a number of seconds in 0.001..10, got {budget_s!r}")
        self.budget_s = float(budget_s)
        self._final_s = {}  # seconds of the last full-quality render per (projector, detector size)
        self.volume = volume
        self.prepared = PreparedVolume(volume)  # one build for every model's projector, kept across switches
        self.backend, self.device = devices.resolve(backend, device)  # the command line names the pair used
        self._projectors = {}
        self._input_args = list(input_args)
        self.shape = tuple(int(v) for v in volume.shape)
        self.spacing = tuple(float(s) for s in volume.spacing)
        box = tuple((n - 1) * s for n, s in zip(self.shape, self.spacing))
        self.limits = Limits(max_size=max_size, box_mm=box)
        g = ViewRequest()
        self.defaults = ViewRequest(
            model=model,
            splat=splat,
            size=size,
            pitch=round(default_pitch(self.shape, self.spacing, size, g.sid, g.sdd), 3),
        )
        self.projector(model, splat)  # load the initial model now: a bad volume fails before the server starts

    def projector(self, model: str, splat: str, req: ViewRequest | None = None) -> CarmProjector:
        """The resident projector of ``(model, splat)`` (``physics``: of the request's kVp, mAs, noise and seed),
        built on first use; the two used last are kept."""
        if model == "physics":
            r = req or self.defaults
            key = (model, r.kvp, r.mas, r.noise)  # the seed goes to each render
        else:
            key = (model, splat)
        proj = self._projectors.pop(key, None)
        fresh = proj is None
        if proj is None and model == "physics":
            # the physics model casts rays with the Warp kernels (Numba has none): Warp on the CPU here
            proj = CarmProjector(
                self.prepared,
                model="physics",
                backend="warp",
                device=self.device or "cpu",
                kvp=key[1],
                mas=key[2],
                noise=key[3],
            )
        elif proj is None:
            method = None if splat == "auto" else "splat"  # auto: the model's default (rays for attenuation)
            proj = CarmProjector(
                self.prepared,
                model=model,
                splat=None if splat == "auto" else splat,
                method=method,
                backend=self.backend,
                device=self.device,
            )
        if fresh:
            # a new model builds its levels now, so its first drag previews warm
            for L in range(proj.max_level + 1):
                proj.renderer.prepare(L)
        self._projectors[key] = proj  # most recent last
        while len(self._projectors) > 2:
            self._projectors.pop(next(iter(self._projectors)))
        return proj

    def warm_levels(self, req: ViewRequest | None = None) -> None:
        """Build every level of the initial model's projector, render the full-quality frame once (timed: what
        :meth:`final_estimate` reads) and previews until their timings settle, before the first page asks."""
        r = req or self.defaults
        proj = self.projector(r.model, r.splat, r)
        g = r.geometry()
        self.render(r)
        for L in range(1, proj.max_level + 1):
            proj.render(g, lod=L)
        for _ in range(3 * len(proj.preview_options(g))):
            proj.preview(g, self.budget_s)

    def _final_key(self, req: ViewRequest):
        model_key = (req.model, req.kvp, req.mas, req.noise) if req.model == "physics" else (req.model, req.splat)
        return model_key, req.size

    def final_estimate(self, req: ViewRequest) -> float | None:
        """Seconds the full-quality frame of ``req`` is expected to take (the last one timed with the same
        projector and detector size); None when none was timed yet."""
        return self._final_s.get(self._final_key(req))

    def info(self) -> dict:
        """The ``hello`` message: volume, defaults and limits for the page."""
        d = self.defaults.to_dict()
        return {
            "type": "hello",
            "shape": list(self.shape),
            "spacing": list(self.spacing),
            "box_mm": list(self.limits.box_mm),
            "max_size": self.limits.max_size,
            "defaults": d,
            "backend": self.backend,
            "device": self.device or "",
            "input": " ".join(self._input_args),
        }

    def command_line(self, req: ViewRequest) -> str:
        """The ``synxray carm`` call that renders this view's image (default window) from the saved files."""
        args = ["synxray", "carm", *self._input_args, "--geometry", "geometry.json", "--model", req.model]
        if req.model == "physics":
            args += [
                "--kvp",
                _fmt(req.kvp),
                "--mas",
                _fmt(req.mas),
                "--look",
                "log",
                "--backend",
                "warp",
                "--device",
                self.device or "cpu",
            ]
            if req.noise:
                args += ["--noise", "--seed", str(req.seed)]
        else:
            args += ([] if req.splat == "auto" else ["--splat", req.splat]) + ["--backend", self.backend]
            if self.backend == "warp":
                args += ["--device", self.device]
        if req.invert:
            args.append("--invert")
        pts = req.needle_points()
        if pts is not None:
            args += ["--needle", *(_fmt(c) for c in pts[0] + pts[1])]
        args += ["-o", "view.png"]
        return shlex.join(args)

    def render(self, req: ViewRequest, extra: dict | None = None) -> bytes:
        """Render, display-map and encode the full-quality view of ``req`` (what its command line writes); returns
        the frame message (``extra`` joins its header)."""
        g = req.geometry()
        t0 = time.perf_counter()
        proj = self.projector(req.model, req.splat, req)
        if req.model == "physics":
            res = proj.render(g, needle=req.make_needle(), seed=req.seed)
        else:
            res = proj.render(g, needle=req.make_needle())
        t1 = time.perf_counter()
        self._final_s[self._final_key(req)] = t1 - t0
        return self._frame(req, g, res, proj.level_for(g), "final", t0, t1, extra)

    def render_preview(self, req: ViewRequest, extra: dict | None = None) -> tuple[bytes, bool]:
        """A frame of ``req`` within :attr:`budget_s` (:meth:`synxray.CarmProjector.preview`); returns
        ``(frame, final)``, ``final`` True when the preview is already the full-quality frame."""
        g = req.geometry()
        t0 = time.perf_counter()
        proj = self.projector(req.model, req.splat, req)
        pv = proj.preview(g, self.budget_s, needle=req.make_needle(), seed=req.seed if req.model == "physics" else None)
        t1 = time.perf_counter()
        stage = "final" if pv.final else "preview"
        return self._frame(req, pv.geometry, pv.image, pv.level, stage, t0, t1, extra), pv.final

    def _frame(self, req, g, res, level, stage, t0, t1, extra):
        from PIL import Image

        img = res.image.detach().cpu().numpy()
        integ = None if res.integral is None else res.integral.detach().cpu().numpy()
        u8 = display_image(req.model, img, integ, req.level, req.width, req.invert)
        buf = io.BytesIO()
        if req.format == "png":
            Image.fromarray(u8).save(buf, format="PNG", compress_level=1)
        else:
            Image.fromarray(u8).save(buf, format="JPEG", quality=req.quality)
        t2 = time.perf_counter()
        pts = req.needle_points()
        header = {
            "type": "frame",
            "id": req.id,
            "stage": stage,
            "lod": int(level),
            "save": req.save,
            "geometry": g.to_dict(),
            "model": req.model,
            "splat": None if req.model == "physics" else req.splat,
            **(
                {"kvp": req.kvp, "mas": req.mas, "noise": req.noise, "seed": req.seed} if req.model == "physics" else {}
            ),
            "level": req.level,
            "width": req.width,
            "invert": req.invert,
            "format": req.format,
            "needle": None if pts is None else {"hub": list(pts[0]), "tip": list(pts[1])},
            "render_ms": round(1e3 * (t1 - t0), 2),
            "encode_ms": round(1e3 * (t2 - t1), 2),
            "command": self.command_line(req),
            **(extra or {}),
        }
        return encode_frame(header, buf.getvalue())
