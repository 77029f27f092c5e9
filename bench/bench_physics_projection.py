"""Physics projection (issue 14): per-material path lengths and ``model="physics"`` renders on the chest CT,
against the one-channel attenuation ray render at the same rays and step.

Volume: the fetched chest CT (``synxray fetch-example chest-ct-nifti``, 512 x 470 x 512 at 0.703 mm,
``load_ct(..., view="ap")``) resampled linearly to 256^3 (1.41 x 1.29 x 1.41 mm), as in
``bench/bench_carm.py``.  Cone beam SID 750 / SDD 1200 mm, 10 degrees cranial, 256^2 pixels of 1.6 mm
or 512^2 of 0.8 mm (the same field).  Step 0.5 of the smallest spacing (0.64 mm) for both renderers.
Cases (resident projectors, kernels compiled, spectrum and mu tables built: warm):

- ``attenuation``: ``CarmProjector(model="attenuation", method="ray").render`` (rays, one channel, exp);
- ``path lengths``: the physics kernel alone, 4 materials (air, lung, soft tissue, bone) in one pass,
  rays included (what the 1.5x target of issue 14 compares with ``attenuation``);
- ``physics``: the whole render, SpekPy 120 kVp / 2.5 mm Al (236 bins of 0.5 keV), no noise;
- ``physics, 2 keV bins + noise, blur, scatter``: ``spectrum.rebin(2.0)``, Poisson and electronic
  noise, a 1-pixel blur and a 0.3 scatter-to-primary ratio;
- ``kernel only``: the two Warp passes on rays computed once (no ray set-up, exp or detector).

The script interleaves the cases round by round (the shared machine's load changes by the minute)
and prints medians with the load average; ``--cold`` also times a fresh projector's first render::

    python bench/bench_physics_projection.py [--sizes 256 512] [--rounds 5] [--cold]

pytest-benchmark (the same cases at 256^2)::

    python -m pytest bench/bench_physics_projection.py --benchmark-columns=median,min,max,rounds
"""

import argparse
import os
import time
from pathlib import Path

import numpy as np
import pytest

from synxray.carm.geometry import Geometry

#: 256^2 at 1.6 mm; 512^2 at 0.8 mm covers the same field.
BASE = Geometry(detector_shape=(256, 256), pixel_pitch=(1.6, 1.6), sid=750.0, sdd=1200.0, secondary=10.0)


def geometry(n):
    return Geometry(detector_shape=(n, n), pixel_pitch=(1.6 * 256 / n,) * 2, sid=750.0, sdd=1200.0, secondary=10.0)


def chest_256():
    """HU float32 (256, 256, 256) and spacing (mm) of the fetched chest CT, or None if it is not fetched."""
    from scipy import ndimage

    import synxray
    from synxray.ct.examples import cache_dir

    path = Path(cache_dir()) / "chest-ct-nifti" / "cxr.nii.gz"
    if not path.is_file():
        return None
    v = synxray.load_ct(str(path), view="ap")
    hu = ndimage.zoom(v.hu, [256 / s for s in v.hu.shape], order=1).astype(np.float32)
    spacing = tuple(float(s * n / 256) for s, n in zip(v.spacing, v.hu.shape))
    return hu, spacing


def projectors(hu, spacing, device="cpu"):
    """The four cases' callables ``f(geometry)`` (resident projectors), by name."""
    from synxray.carm.physics import default_spectrum
    from synxray.carm.projector import CarmProjector

    step = 0.5 * min(spacing)
    att = CarmProjector(hu, model="attenuation", method="ray", spacing=spacing, device=device)
    assert abs(att.renderer.projector(0).step - step) < 1e-12
    phys = CarmProjector(
        hu, model="physics", spacing=spacing, device=device, step=step, spectrum=default_spectrum(120.0)
    )
    fancy = CarmProjector(
        hu,
        model="physics",
        spacing=spacing,
        device=device,
        step=step,
        spectrum=default_spectrum(120.0).rebin(2.0),
        mas=0.05,
        noise={"quantum": True, "electronic": 5.0},
        seed=1,
        blur=1.0,
        scatter=0.3,
    )
    return {
        "attenuation (1 channel)": att.render,
        "path lengths (4 materials)": lambda g: phys.renderer.projector(0).path_lengths([g]),
        "physics, 120 kVp, 236 bins": phys.render,
        "physics, 2 keV bins + noise, blur, scatter": fancy.render,
        **kernels_only(att, phys),
    }


def kernels_only(att, phys):
    """The two Warp passes alone on rays computed once per geometry (no ray set-up, no exp, no detector)."""
    import warp as wp

    from synxray.carm.rays import geometry_rays
    from synxray.kernels import material_warp, ray_warp

    rays = {}

    def _rays(g):
        if g not in rays:
            o, d = (t.numpy() for t in geometry_rays(g, att.shape, att.spacing))
            rays[g] = (
                o,
                d,
                wp.array(o, dtype=wp.vec3d),
                wp.array(d, dtype=wp.vec3d),
                wp.empty(len(o), dtype=wp.float64),
            )
        return rays[g]

    def one(g):
        r = att.renderer.projector(0)
        _, _, wo, wd, out = _rays(g)
        ray_warp.integrate(r._mu, r.spacing, wo, wd, r.method, r.step, r.box, out, r.threads, fast=True)

    def four(g):
        p = phys.renderer.projector(0)
        o, d = _rays(g)[:2]
        material_warp.path_lengths(p._vol, p.spacing, o, d, p.step, threads=p.threads)

    return {"kernel only: attenuation": one, "kernel only: path lengths (4 materials)": four}


def _load():
    return os.getloadavg()[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", type=int, default=[256, 512])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--cold", action="store_true", help="also time a fresh projector's first render")
    args = ap.parse_args(argv)
    data = chest_256()
    if data is None:
        raise SystemExit("fetch the chest CT first: synxray fetch-example chest-ct-nifti")
    hu, spacing = data
    print(
        f"chest CT 256^3, spacing {' x '.join(f'{s:.3f}' for s in spacing)} mm, step {0.5 * min(spacing):.3f} mm, "
        f"threads {os.environ.get('SYNXRAY_THREADS', 'all')} of {os.cpu_count()} CPUs"
    )
    if args.cold:
        from synxray.carm.physics import default_spectrum

        default_spectrum(120.0)  # SpekPy's own start-up is not the renderer's
        for name in ("attenuation (1 channel)", "physics, 120 kVp, 236 bins"):
            l0 = _load()
            t = time.perf_counter()
            f = projectors(hu, spacing)[name]
            f(geometry(args.sizes[0]))
            print(
                f"cold {name} {args.sizes[0]}^2 (projector built + first render): "
                f"{1e3 * (time.perf_counter() - t):.0f} ms, load {l0:.1f} -> {_load():.1f}"
            )
    cases = projectors(hu, spacing)
    for n in args.sizes:
        g = geometry(n)
        for f in cases.values():
            f(g)  # warm
        times = {k: [] for k in cases}
        l0 = _load()
        t_start = time.strftime("%H:%M", time.gmtime())
        for _ in range(args.rounds):
            for k, f in cases.items():
                t = time.perf_counter()
                f(g)
                times[k].append(time.perf_counter() - t)
        l1 = _load()
        att = float(np.median(times["attenuation (1 channel)"]))
        print(f"\n{n}^2, {args.rounds} rounds interleaved, {t_start} UTC, load {l0:.1f} -> {l1:.1f}")
        print("| case | median | min | / attenuation |")
        print("|---|---|---|---|")
        for k, v in times.items():
            med = float(np.median(v))
            print(f"| {k} | {1e3 * med:.0f} ms | {1e3 * min(v):.0f} ms | {med / att:.2f} |")


@pytest.fixture(scope="module")
def cases():
    data = chest_256()
    if data is None:
        pytest.skip("synxray fetch-example chest-ct-nifti first")
    return projectors(*data)


@pytest.mark.parametrize(
    "name",
    [
        "attenuation (1 channel)",
        "path lengths (4 materials)",
        "physics, 120 kVp, 236 bins",
        "physics, 2 keV bins + noise, blur, scatter",
        "kernel only: attenuation",
        "kernel only: path lengths (4 materials)",
    ],
)
def test_render(benchmark, cases, name):
    g = geometry(256)
    cases[name](g)
    benchmark.group = "256^2 from the 256^3 chest CT, one cone view"
    benchmark.extra_info["load"] = _load()
    benchmark.pedantic(cases[name], args=(g,), rounds=5, warmup_rounds=1)


if __name__ == "__main__":
    main()
