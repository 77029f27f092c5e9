"""Probe for issue 10 item 3: does reading each voxel once per batch of views pay on the CPU?

Run: ``python bench/probe_batched_views.py``.  A Numba kernel that loads each
line's weights once into a buffer and walks it for 16 views (S only, counts
cached, per-line extents), against 16 single-view passes of the projector's
kernel; prints CPU ms per view for both (twice) and the largest difference
of the sums (0 expected).  Not part of the library: it measures whether the
batch is worth building.
"""
import time, numpy as np, numba as nb
from synxray.kernels import project_numba as pn
from synxray.geometry import fixed_matrix, rotation_matrix
from synxray.lut import LUT
from synxray.io import phantom_volume
SH=33
@nb.njit(nogil=True)
def batch(vol, wtab, XI, YI, XJ, YJ, DY, Y0, H, W, ext, S):
    # S (V, H*W); per line: weights into a buffer once, then every view walks the buffer
    n,h,w=vol.shape
    V = DY.shape[0]
    buf = np.empty(w)
    xoff = np.int64(H) << 32
    for i in range(n):
        for j in range(h):
            e0 = ext[i,j,0]; e1 = ext[i,j,1]
            if e0 >= e1: continue
            line = vol[i, j]
            for k in range(e0, e1):
                buf[k] = wtab[line[k]]
            for v in range(V):
                X = XI[v,i] + XJ[v,j] + xoff
                if X < 0: continue
                r = X >> SH
                if r >= H: continue
                dy = DY[v]
                t0 = YI[v,i] + YJ[v,j] + (np.int64(W) << 32) + Y0[v]
                ka, kb = pn._on_detector(t0, dy, np.int64(e0), np.int64(e1), W)
                if ka >= kb: continue
                base = r*W
                t = t0 + ka*dy
                cur = t >> SH
                acc = 0.0
                Sv = S[v]
                for k in range(ka, kb):
                    c = t >> SH
                    if c != cur:
                        Sv[base+cur] += acc
                        cur = c; acc = 0.0
                    acc += buf[k]
                    t += dy
                Sv[base+cur] += acc
vol = phantom_volume(256).gray; n=256; H=W=256
wt = LUT().weights().astype(np.float32).astype(np.float64)
ext = pn.line_extents(vol, wt, 1)
angs=[(x, y) for x in range(-120,121,5) for y in range(-30,31,5)][:16]
qs=[fixed_matrix(rotation_matrix(*a)) for a in angs]
T=[pn.axis_terms(q, vol.shape) for q in qs]
XI=np.stack([t[0] for t in T]); YI=np.stack([t[1] for t in T]); XJ=np.stack([t[2] for t in T]); YJ=np.stack([t[3] for t in T])
DY=np.array([2*int(q[1,1]) for q in qs],np.int64); Y0=np.array([-int(q[1,1])*(n-1) for q in qs],np.int64)
S=np.zeros((16,H*W))
batch(vol, wt, XI, YI, XJ, YJ, DY, Y0, H, W, ext, S)
for rep in range(2):
    S[:]=0
    c=time.process_time(); batch(vol, wt, XI, YI, XJ, YJ, DY, Y0, H, W, ext, S); cb=time.process_time()-c
    c=time.process_time()
    for q in qs: pn.accumulate(vol, wt, q, (H,W), 1, count=False, ext=ext)
    cs=time.process_time()-c
    print("batched cpu ms/view %.2f   per-view %.2f" % (1e3*cb/16, 1e3*cs/16))
# check equality
Sref=np.stack([pn.accumulate(vol, wt, q, (H,W), 1, count=False, ext=ext)[0] for q in qs])
print("max diff", np.abs(S.astype(np.float32)-Sref).max())
