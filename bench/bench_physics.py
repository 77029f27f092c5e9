"""Physics after projection (issue 14, synxray.physics): detector signal, noise, blur, scatter.

Path lengths are random (4 materials: air, lung, soft tissue, bone, g/cm^2 of chest-like size);
the spectrum is SpekPy 80 kVp, 2.5 mm Al at dk = 0.5 keV (156 bins), built once, outside the
timing.  pytest-benchmark::

    python -m pytest bench/bench_physics.py --benchmark-columns=median,min,max,rounds

or the script, which prints medians with the load average beside them::

    python bench/bench_physics.py [--sizes 256 512] [--rounds 5]
"""

import argparse
import os
import time

import numpy as np
import pytest
import torch

from synxray.physics import (
    MaterialModel,
    Spectrum,
    add_electronic_noise,
    add_quantum_noise,
    detect,
    detector_blur,
    log_image,
    mass_attenuation,
    scatter,
)

NAMES = ("air", "lung", "soft_tissue", "bone")


def _inputs(n, kvp=80.0):
    spec = Spectrum.from_spekpy(kvp, {"Al": 2.5})
    mu = mass_attenuation(MaterialModel.default().names, spec.energies_kev)
    rng = np.random.default_rng(0)
    L = rng.uniform(0.0, 1.0, (4, n, n)) * np.array([0.03, 5.0, 20.0, 4.0])[:, None, None]
    return L, mu, spec


_CACHE = {}


def _cached(n):
    if n not in _CACHE:
        _CACHE[n] = _inputs(n)
    return _CACHE[n]


@pytest.mark.parametrize("n", [256, 512])
@pytest.mark.parametrize("kind", ["numpy64", "torch32"])
def test_detect(benchmark, n, kind):
    L, mu, spec = _cached(n)
    x = L if kind == "numpy64" else torch.tensor(L, dtype=torch.float32)
    benchmark(lambda: detect(x, mu, spec))


@pytest.mark.parametrize("n", [256, 512])
def test_noise_blur_scatter(benchmark, n):
    L, mu, spec = _cached(n)
    I, I0 = detect(L, mu, spec)

    def chain():
        s = scatter(I, spr=0.5, kernel_sigma_mm=40.0, pixel_pitch=0.8)
        s = detector_blur(s, sigma_px=1.0)
        s = add_quantum_noise(s, seed=1, photons_per_pixel=spec.photons_per_pixel(mas=2.0), flat=I0 * 1.5)
        s = add_electronic_noise(s, 0.001 * I0, seed=1)
        return log_image(s, I0 * 1.5)

    benchmark(chain)


def _median(fn, rounds):
    fn()  # warm
    ts = []
    for _ in range(rounds):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), min(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    print(f"torch threads {torch.get_num_threads()}, cpus {os.cpu_count()}")
    for n in a.sizes:
        L, mu, spec = _inputs(n)
        Lt = torch.tensor(L, dtype=torch.float32)
        I, I0 = detect(L, mu, spec)
        pp = spec.photons_per_pixel(mas=2.0)
        rows = {  # noqa: B023 (each lambda runs inside this iteration)
            "detect numpy float64": lambda: detect(L, mu, spec),
            "detect torch float32": lambda: detect(Lt, mu, spec),
            "scatter (sigma 40 mm at 0.8 mm)": lambda: scatter(I, spr=0.5, kernel_sigma_mm=40.0, pixel_pitch=0.8),
            "detector_blur (sigma 1 px)": lambda: detector_blur(I, sigma_px=1.0),
            "quantum + electronic noise": lambda: add_electronic_noise(
                add_quantum_noise(I, seed=1, photons_per_pixel=pp, flat=I0), 1e-3 * I0, seed=1
            ),
        }
        for name, fn in rows.items():
            load0 = os.getloadavg()[0]
            med, best = _median(fn, a.rounds)
            print(
                f"{n}^2 x {spec.energies_kev.size} bins x 4 materials | {name} | median {med * 1e3:.0f} ms "
                f"| min {best * 1e3:.0f} ms | load {load0:.1f}->{os.getloadavg()[0]:.1f}"
            )


if __name__ == "__main__":
    main()
