"""Detector signal, display looks, noise, blur and scatter for ``model="physics"``.

Every function takes NumPy arrays or torch tensors: torch inputs stay torch on their device,
NumPy inputs stay NumPy.  Random functions draw only from their ``seed`` (a fresh
``numpy.random.Generator`` or ``torch.Generator`` per call, never global state).  Conventions:
``docs/physics.md``.
"""

from __future__ import annotations

import math
from numbers import Integral
from typing import NamedTuple

import numpy as np

from .materials import _check_number
from .spectrum import Spectrum

__all__ = [
    "Detection",
    "add_electronic_noise",
    "add_quantum_noise",
    "auto_window",
    "detect",
    "detector_blur",
    "fluoroscopy",
    "gaussian_mtf",
    "log_image",
    "radiograph",
    "scatter",
    "to_uint8",
    "window",
]

_MODES = {"energy_integrating": 1, "photon_counting": 0}


def _is_torch(x) -> bool:
    try:
        import torch
    except ImportError:  # pragma: no cover
        return False
    return isinstance(x, torch.Tensor)


class Detection(NamedTuple):
    """Result of :func:`detect`: ``signal`` per pixel and ``flat``, the same detector with no object."""

    signal: object
    flat: float


def detect(
    path_lengths,
    mass_mu,
    spectrum: Spectrum,
    *,
    mode="energy_integrating",
    mas=1.0,
    sdd_mm=1000.0,
    pixel_area_mm2=1.0,
    response=None,
    chunk_mb=64.0,
) -> Detection:
    """Expected polychromatic detector signal ``I = sum_E N(E) E^k exp(-sum_m mu_m(E) L_m)``.

    Parameters
    ----------
    path_lengths : ndarray or torch.Tensor (M, H, W) or (V, M, H, W)
        Density-weighted path length of each material along each pixel's ray, g/cm^2 (>= 0).
    mass_mu : array_like (M, E)
        Mass attenuation coefficients, cm^2/g, at ``spectrum.energies_kev``
        (:func:`synxray.physics.mass_attenuation`).
    spectrum : Spectrum
        Photons per bin per mm^2 per mAs at 1 m.
    mode : {"energy_integrating", "photon_counting"}
        ``k = 1`` (signal in keV deposited, ideal absorber) or ``k = 0`` (photon count).
    mas : float
        Tube current-time product, mAs (>= 0).
    sdd_mm : float
        Source-detector distance, mm: fluence scales as ``(1000 / sdd_mm)**2``.
    pixel_area_mm2 : float
        Pixel area, mm^2.
    response : array_like (E,), optional
        Detector absorption efficiency per bin in [0, 1] (default 1: every photon counts).
    chunk_mb : float
        Working memory per chunk of energy bins, MB.

    Returns
    -------
    Detection
        ``signal``: (H, W) or (V, H, W); float64 NumPy for NumPy input; for torch input a tensor
        on the input's device, float64 if the input is float64, else float32.  ``flat``: Python
        float, the signal with ``L = 0``, ``sum_E N(E) E^k``.  ``N(E) = fluence(E) * mas *
        (1000 / sdd_mm)**2 * pixel_area_mm2 * response(E)`` photons.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be 'energy_integrating' or 'photon_counting', got {mode!r}")
    if not isinstance(spectrum, Spectrum):
        raise ValueError(f"spectrum must be a synxray.physics.Spectrum, got {type(spectrum).__name__}")
    k = _MODES[mode]
    mas = _check_number("mas", mas, nonneg=True)
    sdd = _check_number("sdd_mm", sdd_mm, positive=True)
    area = _check_number("pixel_area_mm2", pixel_area_mm2, positive=True)
    chunk = _check_number("chunk_mb", chunk_mb, positive=True)
    mu, w = _energy_weights(spectrum, mass_mu, k, mas, sdd, area, response)
    flat = float(w.sum())
    L, out_shape, torch_in = _flat_paths(path_lengths, mu.shape[0])
    return Detection(_expected_signal(mu, w, L, torch_in, chunk).reshape(out_shape), flat)


def _energy_weights(spectrum, mass_mu, k, mas, sdd, area, response):
    """``(mu (M, E), w (E,))``: mass attenuation per material and energy bin (cm^2/g) and each bin's weight,
    photons per pixel times ``E**k`` times the detector response."""
    E = spectrum.energies_kev.size
    mu = np.asarray(mass_mu, dtype=np.float64)
    if mu.ndim == 1:
        mu = mu[None]
    if mu.ndim != 2 or mu.shape[1] != E:
        raise ValueError(f"mass_mu must be (M, {E}) for this spectrum's {E} bins, got {mu.shape}")
    if not np.all(np.isfinite(mu)) or np.any(mu < 0):
        raise ValueError("mass_mu must be finite and >= 0 (cm^2/g)")
    w = spectrum.fluence * mas * (1000.0 / sdd) ** 2 * area * spectrum.energies_kev**k
    if response is not None:
        r = np.asarray(response, dtype=np.float64)
        if r.shape != (E,) or not np.all(np.isfinite(r)) or np.any(r < 0) or np.any(r > 1):
            raise ValueError(f"response must be ({E},) values in [0, 1]")
        w = w * r
    return mu, w


def _flat_paths(path_lengths, M):
    """``(L, out_shape, torch_in)``: path lengths as ``(M, P)`` pixels (float64 NumPy, or a float torch tensor)."""
    torch_in = _is_torch(path_lengths)
    if torch_in:
        import torch

        L = path_lengths
        if not torch.is_floating_point(L):
            L = L.float()
        dt = torch.float64 if L.dtype == torch.float64 else torch.float32
        L = L.to(dt)
    else:
        L = np.asarray(path_lengths, dtype=np.float64)
    if L.ndim not in (3, 4) or L.shape[-3] != M:
        raise ValueError(
            f"path_lengths must be (M, H, W) or (V, M, H, W) with M = {M} materials "
            f"(mass_mu rows), got {tuple(L.shape)}"
        )
    out_shape = tuple(L.shape[:-3]) + tuple(L.shape[-2:])
    if L.ndim == 4:
        L = L.permute(1, 0, 2, 3) if torch_in else np.moveaxis(L, 1, 0)
    L = L.reshape(M, -1)
    bad = (~torch.isfinite(L)).any() | (L < 0).any() if torch_in else (not np.all(np.isfinite(L)) or np.any(L < 0))
    if bool(bad):
        raise ValueError("path_lengths must be finite and >= 0 (g/cm^2)")
    return L, out_shape, torch_in


def _expected_signal(mu, w, L, torch_in, chunk):
    """``sum_e w_e exp(-sum_m mu[m, e] L[m, p])`` per pixel ``p``, energy bins in chunks of at most ``chunk`` MiB."""
    P = L.shape[1]
    E = mu.shape[1]
    itemsize = L.element_size() if torch_in else 8  # float32 or float64
    eb = max(1, int(chunk * 2**20 // (max(P, 1) * itemsize)))

    if torch_in:
        import torch

        mu_t = torch.as_tensor(mu, dtype=L.dtype, device=L.device)
        w_t = torch.as_tensor(w, dtype=L.dtype, device=L.device)
        acc = torch.zeros(P, dtype=L.dtype, device=L.device)
        for a in range(0, E, eb):
            A = torch.mm(mu_t[:, a : a + eb].T, L)  # (e, P) exponents, in place from here on
            A.neg_().exp_()
            acc.addmv_(A.T, w_t[a : a + eb])
        return acc
    acc = np.zeros(P)
    buf = np.empty((min(eb, E), P))
    for a in range(0, E, eb):
        A = buf[: min(eb, E - a)]
        np.matmul(mu[:, a : a + eb].T, L, out=A)
        np.negative(A, out=A)
        np.exp(A, out=A)
        acc += w[a : a + eb] @ A
    return acc


# -- display looks --------------------------------------------------------------------------------
def log_image(I, I0, *, floor=1e-12):
    """Line-integral look ``-log(I / I0)``, with ``I / I0`` clipped to ``[floor, inf)`` (no NaN/inf).

    Parameters
    ----------
    I : ndarray or torch.Tensor
        Detector signal (noisy counts may be 0 or, after electronic noise, negative).
    I0 : float or array broadcastable to ``I``
        Flat-field signal (> 0).
    floor : float
        Smallest ratio kept, in (0, 1): caps the output at ``-log(floor)`` (27.6 by default).

    Returns
    -------
    Same type as ``I``, float: dimensionless line integral (0 for air, larger through bone).
    """
    fl = _check_number("floor", floor, positive=True)
    if fl >= 1:
        raise ValueError(f"floor must lie in (0, 1), got {fl:g}")
    if _is_torch(I):
        import torch

        I0t = torch.as_tensor(I0, dtype=I.dtype if torch.is_floating_point(I) else torch.float32, device=I.device)
        if bool((I0t <= 0).any()) or not bool(torch.isfinite(I0t).all()):
            raise ValueError("I0 must be finite and > 0")
        r = torch.nan_to_num(I / I0t, nan=fl, posinf=1.0 / fl, neginf=fl)
        return -torch.log(torch.clamp(r, min=fl))
    I0a = np.asarray(I0, dtype=np.float64)
    if np.any(I0a <= 0) or not np.all(np.isfinite(I0a)):
        raise ValueError("I0 must be finite and > 0")
    r = np.nan_to_num(np.asarray(I, dtype=np.float64) / I0a, nan=fl, posinf=1.0 / fl, neginf=fl)
    return -np.log(np.maximum(r, fl))


def auto_window(img, percentiles=(0.5, 99.5)) -> tuple[float, float]:
    """A display window ``(lo, hi)`` from percentiles of ``img`` (NumPy or torch)."""
    p0, p1 = (float(p) for p in percentiles)
    if not 0 <= p0 < p1 <= 100:
        raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {percentiles}")
    a = img.detach().cpu().numpy() if _is_torch(img) else np.asarray(img)
    lo, hi = np.percentile(a[np.isfinite(a)], [p0, p1])
    if hi <= lo:
        hi = lo + 1.0
    return float(lo), float(hi)


def window(img, lo, hi):
    """``clip((img - lo) / (hi - lo), 0, 1)``: a display window (NumPy or torch)."""
    lo = _check_number("lo", lo)
    hi = _check_number("hi", hi)
    if hi <= lo:
        raise ValueError(f"window needs hi > lo, got lo={lo:g}, hi={hi:g}")
    x = (img - lo) / (hi - lo)
    return x.clamp(0.0, 1.0) if _is_torch(x) else np.clip(x, 0.0, 1.0)


_apply_window = window


def radiograph(I, I0, *, window=None, percentiles=(0.5, 99.5), floor=1e-12):
    """Radiograph (film) look: windowed ``-log(I / I0)`` in [0, 1], bone bright, air dark.

    ``window=(lo, hi)`` in line-integral units, else :func:`auto_window` at ``percentiles``.
    """
    p = log_image(I, I0, floor=floor)
    lo, hi = auto_window(p, percentiles) if window is None else window
    return _apply_window(p, lo, hi)


def fluoroscopy(I, I0, *, window=None, percentiles=(0.5, 99.5), gamma=1.0, floor=1e-12):
    """Fluoroscopy look: the radiograph inverted (bone dark, air bright), then a display gamma.

    ``out = (1 - radiograph(I, I0)) ** gamma`` in [0, 1]; ``gamma > 0`` (1: none; < 1 brightens
    the darker, denser parts).  A display convention, not detector physics.
    """
    g = _check_number("gamma", gamma, positive=True)
    r = radiograph(I, I0, window=window, percentiles=percentiles, floor=floor)
    return (1.0 - r) ** g


def to_uint8(img01):
    """[0, 1] image -> uint8 NumPy array (``round(255 * x)``), torch input moved to the CPU."""
    a = img01.detach().cpu().numpy() if _is_torch(img01) else np.asarray(img01, dtype=np.float64)
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)


# -- noise ----------------------------------------------------------------------------------------
_STREAM_QUANTUM, _STREAM_ELECTRONIC = 1, 2


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, (Integral, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def _np_rng(seed, stream):
    return np.random.default_rng([_check_seed(seed), stream])


def _torch_gen(seed, stream, device):
    import torch

    g = torch.Generator(device=device)
    g.manual_seed((_check_seed(seed) * 1000003 + stream) % (2**63))
    return g


def add_quantum_noise(signal, photons_per_pixel=None, seed=None, *, flat=None, gain=None):
    """Poisson quantum noise on the expected photon counts behind ``signal``.

    The counts are ``signal * photons_per_pixel / flat`` when ``photons_per_pixel`` (the flat
    field's expected photons per pixel, e.g. :meth:`Spectrum.photons_per_pixel` for a dose) and
    ``flat`` (the flat-field signal) are given; else ``signal / gain`` (``gain``: signal units per
    photon); else ``signal`` itself is the expected count (``detect(mode="photon_counting")``).
    The Poisson draw is scaled back to the units of ``signal``.  For an energy-integrating signal
    this treats every photon as carrying the flat field's mean energy: an approximation that
    ignores the spread of photon energies (the Swank factor).

    Parameters
    ----------
    signal : ndarray or torch.Tensor
        Expected signal, >= 0.
    seed : int
        >= 0; the same seed gives the same image.
    photons_per_pixel, flat, gain : float, optional
        See above; all > 0 (``photons_per_pixel`` >= 0 is the dose; 0 photons gives zeros).

    Returns
    -------
    Noisy signal, same type, shape and device (float64 NumPy, torch float of the input).
    """
    if seed is None:
        raise ValueError("seed is required (an integer >= 0): the same seed gives the same image")
    _check_seed(seed)
    if photons_per_pixel is not None:
        if gain is not None:
            raise ValueError("give photons_per_pixel (with flat) or gain, not both")
        n0 = _check_number("photons_per_pixel", photons_per_pixel, nonneg=True)
        if flat is None:
            raise ValueError("photons_per_pixel needs flat= (the flat-field signal it corresponds to)")
        f = _check_number("flat", flat, positive=True)
        scale = f / n0 if n0 > 0 else None
    elif gain is not None:
        scale = _check_number("gain", gain, positive=True)
    else:
        if flat is not None:
            raise ValueError("flat= is used with photons_per_pixel=; give both or neither")
        scale = 1.0
    if _is_torch(signal):
        import torch

        x = signal if torch.is_floating_point(signal) else signal.float()
        if bool((x < 0).any()) or not bool(torch.isfinite(x).all()):
            raise ValueError("signal must be finite and >= 0 for Poisson noise")
        if scale is None:
            return torch.zeros_like(x)
        g = _torch_gen(seed, _STREAM_QUANTUM, x.device)
        return torch.poisson(x / scale, generator=g) * scale
    x = np.asarray(signal, dtype=np.float64)
    if np.any(x < 0) or not np.all(np.isfinite(x)):
        raise ValueError("signal must be finite and >= 0 for Poisson noise")
    rng = _np_rng(seed, _STREAM_QUANTUM)
    if scale is None:
        return np.zeros_like(x)
    return rng.poisson(x / scale).astype(np.float64) * scale


def add_electronic_noise(signal, sigma, seed):
    """Additive Gaussian electronic noise of standard deviation ``sigma`` (signal units, >= 0)."""
    s = _check_number("sigma", sigma, nonneg=True)
    if _is_torch(signal):
        import torch

        x = signal if torch.is_floating_point(signal) else signal.float()
        g = _torch_gen(seed, _STREAM_ELECTRONIC, x.device)
        return x + s * torch.randn(x.shape, generator=g, dtype=x.dtype, device=x.device)
    x = np.asarray(signal, dtype=np.float64)
    return x + s * _np_rng(seed, _STREAM_ELECTRONIC).standard_normal(x.shape)


# -- blur and scatter -----------------------------------------------------------------------------
def gaussian_mtf(freq_cycles_per_px, sigma_px):
    """MTF of a Gaussian PSF of ``sigma_px`` pixels: ``exp(-2 pi^2 sigma^2 f^2)``, f in cycles/pixel."""
    f = np.asarray(freq_cycles_per_px, dtype=np.float64)
    return np.exp(-2.0 * math.pi**2 * float(sigma_px) ** 2 * f**2)


def _sym_index(n, left, total):
    # indices of a symmetric (edge-repeating) extension of length `total` starting `left` before 0
    idx = np.arange(-left, total - left) % (2 * n)
    return np.where(idx < n, idx, 2 * n - 1 - idx)


def _one_pitch(pixel_pitch, pixel_pitch_mm, *, required):
    # pixel_pitch (mm, as Geometry names it) or its alias pixel_pitch_mm; not both
    if pixel_pitch is not None and pixel_pitch_mm is not None:
        raise ValueError("give pixel_pitch or pixel_pitch_mm (the same thing, mm), not both")
    p = pixel_pitch if pixel_pitch is not None else pixel_pitch_mm
    if p is None and required:
        raise ValueError("pixel_pitch (mm, one value or (row, column)) is required")
    return p


def _pitch(pixel_pitch):
    p = np.broadcast_to(np.asarray(pixel_pitch, dtype=np.float64), (2,))
    if not np.all(np.isfinite(p)) or np.any(p <= 0):
        raise ValueError(f"pixel_pitch must be > 0 (one value or (row, column)), got {pixel_pitch!r}")
    return float(p[0]), float(p[1])


def _fft_filter(img, transfer, pad):
    """Filter the last two axes of ``img`` by ``transfer(fy, fx)`` (cycles/pixel), symmetric padding."""
    from scipy.fft import next_fast_len

    H, W = img.shape[-2:]
    py, px = pad
    Ny, Nx = next_fast_len(H + 2 * py, real=True), next_fast_len(W + 2 * px, real=True)
    iy, ix = _sym_index(H, py, Ny), _sym_index(W, px, Nx)
    fy = np.fft.fftfreq(Ny)[:, None]
    fx = np.fft.rfftfreq(Nx)[None, :]
    T = transfer(fy, fx)
    if _is_torch(img):
        import torch

        x = img if torch.is_floating_point(img) else img.float()
        dev = x.device
        xp = x.index_select(-2, torch.as_tensor(iy, device=dev)).index_select(-1, torch.as_tensor(ix, device=dev))
        Tt = torch.as_tensor(T, dtype=x.dtype, device=dev)
        y = torch.fft.irfft2(torch.fft.rfft2(xp) * Tt, s=(Ny, Nx))
        return y[..., py : py + H, px : px + W].contiguous()
    x = np.asarray(img, dtype=np.float64)
    xp = x[..., iy, :][..., ix]
    y = np.fft.irfft2(np.fft.rfft2(xp) * T, s=(Ny, Nx))
    return np.ascontiguousarray(y[..., py : py + H, px : px + W])


def _check_image(img, name="img"):
    shape = tuple(img.shape)
    if len(shape) < 2 or shape[-1] < 1 or shape[-2] < 1:
        raise ValueError(f"{name} must have at least 2 dimensions (..., H, W), got shape {shape}")
    return shape


def detector_blur(img, *, sigma_px=None, mtf=None, pixel_pitch=None, pad_px=None, pixel_pitch_mm=None):
    """Detector blur in Fourier space: a Gaussian PSF or a measured (sampled) MTF.

    Parameters
    ----------
    img : ndarray or torch.Tensor (..., H, W)
        Image (the signal before log), filtered over its last two axes.
    sigma_px : float, optional
        Gaussian PSF standard deviation in pixels (>= 0): transfer ``exp(-2 pi^2 sigma^2 f^2)``.
    mtf : (freqs, values), optional
        A radially symmetric MTF sampled at increasing ``freqs`` >= 0 (cycles/mm when
        ``pixel_pitch`` is given, else cycles/pixel), values in [0, 1] with ``values[0]`` the
        MTF at the lowest frequency; linear interpolation, held at the end values outside.
    pixel_pitch : float or (float, float), optional
        Pixel pitch (row, column) in mm, for an MTF in cycles/mm (alias ``pixel_pitch_mm``).
    pad_px : int or (int, int), optional
        Symmetric padding against wrap-around; default ``ceil(4 sigma)`` for a Gaussian, a quarter
        of the image for an MTF.

    Returns
    -------
    Filtered image, same type, shape and device (float64 NumPy).
    """
    H, W = _check_image(img)[-2:]
    pixel_pitch = _one_pitch(pixel_pitch, pixel_pitch_mm, required=False)
    if (sigma_px is None) == (mtf is None):
        raise ValueError("give exactly one of sigma_px= (Gaussian) or mtf=(freqs, values)")
    if sigma_px is not None:
        s = _check_number("sigma_px", sigma_px, nonneg=True)
        if pixel_pitch is not None:
            raise ValueError("pixel_pitch is for mtf= in cycles/mm; sigma_px is in pixels")
        default_pad = (int(math.ceil(4 * s)),) * 2

        def transfer(fy, fx):
            return np.exp(-2.0 * math.pi**2 * s**2 * (fy**2 + fx**2))
    else:
        try:
            fq, val = (np.asarray(a, dtype=np.float64) for a in mtf)
        except (TypeError, ValueError):
            raise ValueError("mtf must be a pair (freqs, values) of 1-D arrays") from None
        if fq.ndim != 1 or fq.shape != val.shape or fq.size < 2:
            raise ValueError("mtf freqs and values must be 1-D arrays of the same length >= 2")
        if not (
            np.all(np.isfinite(fq))
            and np.all(np.isfinite(val))
            and np.all(np.diff(fq) > 0)
            and fq[0] >= 0
            and np.all(val >= 0)
            and np.all(val <= 1)
        ):
            raise ValueError("mtf freqs must be finite, >= 0 and increasing; values finite in [0, 1]")
        py_mm, px_mm = _pitch(pixel_pitch) if pixel_pitch is not None else (1.0, 1.0)
        default_pad = (H // 4, W // 4)

        def transfer(fy, fx):
            f = np.sqrt((fy / py_mm) ** 2 + (fx / px_mm) ** 2)  # cycles/mm (or cycles/px at pitch 1)
            return np.interp(f, fq, val)

    pad = default_pad if pad_px is None else tuple(int(p) for p in np.broadcast_to(pad_px, (2,)))
    if min(pad) < 0:
        raise ValueError(f"pad_px must be >= 0, got {pad_px!r}")
    return _fft_filter(img, transfer, pad)


def scatter(primary, *, spr, kernel_sigma_mm, pixel_pitch=None, return_scatter=False, pixel_pitch_mm=None):
    """Scatter estimate by convolution: ``S = spr * (G * primary)``, added to the primary.

    An approximation after the convolution-kernel approach of Love & Kruger (Med. Phys. 14,
    178-185, 1987) and Ohnesorge, Flohr & Klingenbeck-Regn (Eur. Radiol. 9, 563-569, 1999): the
    scatter is a broad, normalised Gaussian ``G`` of the primary, scaled to a given
    scatter-to-primary ratio.  It has no object- or energy-dependent kernel and no anti-scatter
    grid; on a flat field ``S / primary == spr`` exactly.

    Parameters
    ----------
    primary : ndarray or torch.Tensor (..., H, W)
        Primary signal.
    spr : float or array broadcastable to ``primary``
        Scatter-to-primary ratio(s), >= 0 (applied to the primary before the convolution).
    kernel_sigma_mm : float
        Kernel standard deviation on the detector, mm (> 0; tens of mm for patient scatter).
    pixel_pitch : float or (float, float)
        Pixel pitch (row, column), mm (alias ``pixel_pitch_mm``).
    return_scatter : bool
        Return ``S`` alone instead of ``primary + S``.
    """
    H, W = _check_image(primary, "primary")[-2:]
    pixel_pitch = _one_pitch(pixel_pitch, pixel_pitch_mm, required=True)
    if _is_torch(spr):
        bad = bool((spr < 0).any()) or not bool(spr.isfinite().all())
    else:
        sa = np.asarray(spr, dtype=np.float64)
        bad = bool(np.any(sa < 0)) or not bool(np.all(np.isfinite(sa)))
    if bad:
        raise ValueError(f"spr must be finite and >= 0, got {spr!r}")
    sig = _check_number("kernel_sigma_mm", kernel_sigma_mm, positive=True)
    py_mm, px_mm = _pitch(pixel_pitch)
    sy, sx = sig / py_mm, sig / px_mm

    def transfer(fy, fx):
        return np.exp(-2.0 * math.pi**2 * ((sy * fy) ** 2 + (sx * fx) ** 2))

    if _is_torch(primary):
        weighted = primary * spr
    else:
        weighted = np.asarray(primary, dtype=np.float64) * np.asarray(spr, dtype=np.float64)
    S = _fft_filter(weighted, transfer, (min(int(math.ceil(3 * sy)), 4 * H), min(int(math.ceil(3 * sx)), 4 * W)))
    if return_scatter:
        return S
    return (primary if _is_torch(primary) else np.asarray(primary, dtype=np.float64)) + S
