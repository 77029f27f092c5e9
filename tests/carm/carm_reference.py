"""Independent references of the C-arm tests: the pinhole formula, point and ball volumes, and a float64
voxel-driven cone beam written from the documented conventions only."""

import math

import numpy as np

import synxray
from synxray.carm.geometry import Geometry

AIR = -1000.0


def point_volume(shape, voxels, hu=0.0):
    vol = np.full(shape, AIR, np.float32)
    for v in voxels:
        vol[v] = hu
    return vol


def pinhole(c, iso, sid, sdd, pitch, pp, det, rot=None):
    """Continuous pixel (row, col) of CT-frame point ``c`` (mm), written from the module's stated conventions."""
    x, y, z = c[1] - iso[1], c[2] - iso[2], c[0] - iso[0]
    if rot is not None:
        x, y, z = rot(x, y, z)
    d = z + sid
    u, v = sdd * x / d, sdd * y / d
    return (u + pp[0]) / pitch[0] + (det[0] - 1) / 2, (v + pp[1]) / pitch[1] + (det[1] - 1) / 2


def centroid(img):
    img = np.asarray(img, dtype=np.float64)
    r, c = np.indices(img.shape)
    s = img.sum()
    return (r * img).sum() / s, (c * img).sum() / s


def ball(n, radius_vox, hu=0.0):
    c = (n - 1) / 2
    i, j, k = np.ogrid[:n, :n, :n]
    inside = (i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2 <= radius_vox**2
    return np.where(inside, np.float32(hu), np.float32(AIR))


# -- independent float64 reference of the voxel-driven cone beam (issue 15.8) ------------------------
# Written from the conventions in the synxray.carm and synxray.carm.projector docstrings only: no
# Geometry.matrix, no axis_tables, no kernel code.  Per (sub-)voxel centre in CT-frame mm: centre on
# the isocentre, rotate (Ry, then Rx, then the in-plane turn, each written out), pinhole divide,
# then splat in float64 with np.add.at.


def _rotate(x, y, z, primary, secondary, inplane):
    a, b, g = (math.radians(v) for v in (secondary, primary, inplane))
    x, z = x * math.cos(a) + z * math.sin(a), -x * math.sin(a) + z * math.cos(a)  # Ry(secondary)
    y, z = y * math.cos(b) - z * math.sin(b), y * math.sin(b) + z * math.cos(b)  # Rx(primary)
    x, y = x * math.cos(g) - y * math.sin(g), x * math.sin(g) + y * math.cos(g)  # in-plane
    return x, y, z


def _edge_on_detector(g, edge):
    """Root sum of squares of the sub-voxel edges projected on the detector row and column directions (mm)."""
    out = np.zeros(2)
    for ax in range(3):
        e = [0.0, 0.0, 0.0]
        e[ax] = edge[ax]
        x, y, _ = _rotate(e[1], e[2], e[0], g.primary, g.secondary, g.inplane)  # CT axis 1 -> x, 2 -> y, 0 -> z
        out += np.array([x, y]) ** 2
    return np.sqrt(out)


def _weights_1d(x, width, mode, n):
    """Pixels and weights of one axis for positions ``x`` (float64), or None where the splat drops them."""
    if mode == "nearest":
        return [(np.floor(x + 0.5), np.ones_like(x))]
    if mode == "bilinear":
        f = np.floor(x)
        return [(f, 1.0 - (x - f)), (f + 1, x - f)]
    # area: overlap of [x - width/2, x + width/2] with pixel [p - 1/2, p + 1/2], over the width
    lo, hi = x - width / 2, x + width / 2
    q = np.floor(x + 0.5)
    return [
        (q + o, np.clip(np.minimum(hi, q + o + 0.5) - np.maximum(lo, q + o - 0.5), 0, None) / width)
        for o in range(-3, 4)
    ]


def cone_reference(values, geometry, spacing, supersample=(1, 1, 1), splat="nearest", model="lut", lam=3.6):
    """Float64 cone-beam image: ``lut`` (``values`` = gray uint8) or ``attenuation`` (``values`` = mu 1/mm).

    lut: ``I = lam * sum w(g) f / sum f`` with ``f = (sid / d)**2`` (0 where the sum of ``f`` is 0);
    attenuation: ``sum mu V / d**2 / (pr pc cos(theta) / sdd**2)``.  Returns (H, W) float64.
    """
    g = geometry
    n, h, w = values.shape
    s = [int(v) for v in supersample]
    idx = [(np.arange(N * S) + 0.5) / S - 0.5 for N, S in zip((n, h, w), s)]
    I, J, K = np.meshgrid(*idx, indexing="ij")
    src = values[np.floor(I + 0.5).astype(int), np.floor(J + 0.5).astype(int), np.floor(K + 0.5).astype(int)]
    c0, c1, c2 = I * spacing[0], J * spacing[1], K * spacing[2]
    iso = g.isocenter or tuple((N - 1) / 2 * sp for N, sp in zip((n, h, w), spacing))
    x, y, z = _rotate(c1 - iso[1], c2 - iso[2], c0 - iso[0], g.primary, g.secondary, g.inplane)
    d = z + g.sid
    H, W = g.detector_shape
    pr, pc = g.pixel_pitch
    row = (g.sdd * x / d + g.principal_point[0]) / pr + (H - 1) / 2
    col = (g.sdd * y / d + g.principal_point[1]) / pc + (W - 1) / 2
    ext = _edge_on_detector(g, [sp / S for sp, S in zip(spacing, s)])
    wr, wc = (np.minimum(e * g.sdd / (d * p), 4.0) for e, p in zip(ext, (pr, pc)))  # clipped at 4 pixels
    if model == "lut":
        f = (g.sid / d) ** 2
        fields = [synxray.LUT().weights()[src] * f, f]
    else:
        fields = [src / d**2]
    out = [np.zeros((H, W)) for _ in fields]
    for rr, ar in _weights_1d(row.ravel(), wr.ravel(), splat, H):
        for cc, ac in _weights_1d(col.ravel(), wc.ravel(), splat, W):
            ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W) & (d.ravel() > 0)
            for o, v in zip(out, fields):
                np.add.at(o, (rr[ok].astype(int), cc[ok].astype(int)), (v.ravel() * ar * ac)[ok])
    if model == "lut":
        S, D = out
        return np.where(D > 0, lam * S / np.where(D > 0, D, 1.0), 0.0)
    u = (np.arange(H) - (H - 1) / 2) * pr - g.principal_point[0]
    v = (np.arange(W) - (W - 1) / 2) * pc - g.principal_point[1]
    cos = g.sdd / np.sqrt(g.sdd**2 + u[:, None] ** 2 + v[None, :] ** 2)
    return out[0] * (np.prod(spacing) / np.prod(s)) / (pr * pc * cos / g.sdd**2)


REF_GEOM = Geometry(
    detector_shape=(30, 26),
    pixel_pitch=(1.2, 1.4),
    sid=160.0,
    sdd=290.0,
    primary=27.0,
    secondary=-14.0,
    inplane=8.0,
    principal_point=(1.7, -2.6),
)


def ref_volume(seed=3, shape=(14, 17, 15)):
    rng = np.random.default_rng(seed)
    gray = rng.integers(0, 256, shape).astype(np.uint8)
    gray[rng.random(shape) < 0.3] = 0  # air runs: the kernels skip them, the reference does not
    return gray
