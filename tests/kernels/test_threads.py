"""CPU threads (issue 10 item 1): fixed partitions, private sums, a reduction in a fixed order.

Every check compares against a result computed another way: one thread, a
serial loop of renders, or float64 NumPy.
"""

import logging
import threading

import numpy as np
import pytest

import synxray
from synxray.kernels import project_warp, threads
from synxray.parallel.lut import LUT

CPU_BACKENDS = ["warp", "numba"]
MODES = [
    dict(),
    dict(splat="bilinear"),
    dict(supersample=2),
    dict(accumulate="float64"),
    dict(accumulate="fixed"),
    dict(accumulate="fixed", splat="bilinear", supersample=2),
]
_ids = lambda m: "-".join(f"{k}={v}" for k, v in m.items()) or "default"  # noqa: E731


def _vol(seed, shape=(23, 19, 29), air=0.3):
    rng = np.random.default_rng(seed)
    v = rng.integers(0, 256, shape, dtype=np.uint8)
    v[rng.random(shape) < air] = 0
    return v


def _views(backend, vol, angles, threads_, **mode):
    proj = synxray.Projector(
        vol, backend=backend, device="cpu", detector_shape=(31, 37), cache_counts=False, threads=threads_, **mode
    )
    return np.stack([np.concatenate([a.cpu().numpy().ravel() for a in proj.project(ang)]) for ang in angles])


ANGLES = [(20.0, -10.0), (-73.0, 41.0), (135.0, 200.0)]


@pytest.mark.parametrize("mode", MODES, ids=_ids)
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_repeated_multithreaded_runs_are_bit_identical(backend, mode):
    vol = _vol(1)
    runs = [_views(backend, vol, ANGLES, 4, **mode) for _ in range(3)]
    for r in runs[1:]:
        assert np.array_equal(r, runs[0])


@pytest.mark.parametrize("mode", [m for m in MODES if m.get("accumulate") == "fixed"], ids=_ids)
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_fixed_is_bit_identical_for_every_thread_count(backend, mode):
    vol = _vol(2)
    one = _views(backend, vol, ANGLES, 1, **mode)
    for t in (2, 3, 7, 64):
        assert np.array_equal(_views(backend, vol, ANGLES, t, **mode), one), t


@pytest.mark.parametrize("mode", [m for m in MODES if m.get("accumulate") != "fixed"], ids=_ids)
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_float_sums_agree_across_thread_counts(backend, mode):
    # counts are exact integers (nearest) or sums of the same fractions; float64 partial sums
    # make the float results agree far below float32 resolution
    vol = _vol(3)
    one = _views(backend, vol, ANGLES, 1, **mode)
    four = _views(backend, vol, ANGLES, 4, **mode)
    np.testing.assert_allclose(four, one, rtol=1e-6, atol=1e-9)


def test_several_projectors_on_several_threads_match_serial_results():
    # 8 Python threads, each with its own projector (both backends, several modes and volumes),
    # rendering at once; each thread's images must equal the same renders done one after another
    jobs = []
    for t in range(8):
        backend = CPU_BACKENDS[t % 2]
        mode = MODES[t % len(MODES)]
        jobs.append((backend, mode, _vol(10 + t, (17 + t, 21, 25)), [(5.0 * t, -3.0 * t), (90.0 - t, 33.0)]))

    def render_all(job):
        backend, mode, vol, angles = job
        proj = synxray.Projector(vol, backend=backend, device="cpu", threads=3, cache_counts=True, **mode)
        return [proj.render(a).numpy().copy() for a in angles for _ in range(3)]

    serial = [render_all(j) for j in jobs]
    results = [None] * len(jobs)
    errors = []
    barrier = threading.Barrier(len(jobs))

    def worker(i):
        try:
            barrier.wait()
            results[i] = render_all(jobs[i])
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    pool = [threading.Thread(target=worker, args=(i,)) for i in range(len(jobs))]
    for th in pool:
        th.start()
    for th in pool:
        th.join(timeout=120)
    assert not errors, errors
    for got, want in zip(results, serial):
        assert got is not None
        for a, b in zip(got, want):
            assert np.array_equal(a, b)


def test_default_threads_from_environment(monkeypatch):
    vol = _vol(4, (5, 6, 7))
    monkeypatch.setenv(threads.ENV, "3")
    assert synxray.Projector(vol, device="cpu").threads == 3
    monkeypatch.delenv(threads.ENV)
    assert synxray.Projector(vol, device="cpu").threads == threads.cpu_count()
    monkeypatch.setenv(threads.ENV, "many")
    with pytest.raises(ValueError, match=r"\$SYNXRAY_THREADS must be an integer"):
        synxray.Projector(vol, device="cpu")


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "2", 10**6])
def test_bad_thread_counts_are_refused(bad):
    with pytest.raises(ValueError, match="threads must be an integer"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), device="cpu", threads=bad)


def test_partition_bounds_are_fixed_and_cover_the_range():
    for length in (1, 2, 7, 64, 513):
        for parts in (1, 2, 3, 8, 1000):
            p = threads.partition(length, parts)
            assert p[0][0] == 0 and p[-1][1] == length
            assert all(a[1] == b[0] for a, b in zip(p, p[1:])) and all(hi > lo for lo, hi in p)
            assert len(p) <= parts and p == threads.partition(length, parts)


def test_run_parts_raises_after_every_part_finished():
    done = []

    def fn(p, lo, hi):
        if p == 1:
            raise RuntimeError("part 1 failed")
        done.append(p)
        return p

    with pytest.raises(RuntimeError, match="part 1 failed"):
        threads.run_parts(fn, threads.partition(40, 4))
    assert sorted(done) == [0, 2, 3]


def test_warp_falls_back_to_one_thread_when_threaded_launches_disagree(monkeypatch, caplog):
    # a Warp build whose concurrent CPU launches corrupt results: the self-check must see it,
    # warn once, and the renders must equal the one-thread result
    real = threads.run_parts

    def corrupting(fn, parts):
        out = real(fn, parts)
        if len(parts) < 2:
            return out
        S, D = out[-1]
        return out[:-1] + [(S * 0.5, D)]

    monkeypatch.setattr(project_warp, "run_parts", corrupting)
    monkeypatch.setattr(project_warp, "_threads_state", {})
    vol = _vol(5)
    with caplog.at_level(logging.WARNING, logger="synxray.kernels"):
        got = synxray.Projector(vol, backend="warp", device="cpu", threads=4, cache_counts=False).render((20.0, -10.0))
    assert "running on one thread" in caplog.text
    assert project_warp._threads_state["cpu"] is False
    want = synxray.Projector(vol, backend="warp", device="cpu", threads=1, cache_counts=False).render((20.0, -10.0))
    assert np.array_equal(got.numpy(), want.numpy())


def test_threaded_render_matches_float64_numpy_at_zero_angles():
    # (0, 0): each bin is the mean of w over its column of slices (float64 NumPy, no kernel code)
    vol = _vol(6, (40, 9, 11))
    expect = 3.6 * LUT().weights()[vol].mean(axis=0)
    for backend in CPU_BACKENDS:
        img = synxray.render(vol, (0.0, 0.0), backend=backend, device="cpu", threads=5).numpy()
        np.testing.assert_allclose(img, expect, rtol=1e-6)
