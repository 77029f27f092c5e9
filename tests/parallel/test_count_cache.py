"""The count cache's byte budget ($SYNXRAY_COUNT_CACHE_MB) and its reuse across volumes of one shape."""

import numpy as np
import pytest

import synxray
from synxray._shared.cache import COUNT_CACHE, CountCache
from synxray.cli import main
from synxray.parallel.projector import COUNT_CACHE_ENV


def test_budget_comes_from_the_environment_and_evicts_least_recent_first(monkeypatch):
    monkeypatch.setenv(COUNT_CACHE_ENV, "1")  # 1 MiB
    cache = CountCache()
    a = np.zeros(100_000, np.int32)  # 400 kB each: two fit in 1 MiB, three do not
    for key in "abc":
        cache.put(key, a, a.nbytes)
    assert cache.max_bytes == 2**20 and len(cache) == 2 and cache.nbytes == 2 * a.nbytes
    assert cache.get("a") is None and cache.get("b") is a and cache.get("c") is a
    cache.put("d", a, a.nbytes)  # "b" was used before "c": it goes
    assert cache.get("b") is None and cache.get("c") is a and cache.get("d") is a
    cache.max_bytes = a.nbytes  # shrinking evicts at once
    assert len(cache) == 1 and cache.get("d") is a


def test_zero_caches_nothing_and_the_default_is_256_mib(monkeypatch):
    monkeypatch.setenv(COUNT_CACHE_ENV, "0")
    cache = CountCache()
    cache.put("a", np.zeros(4, np.int32), 16)
    assert len(cache) == 0 and cache.get("a") is None
    monkeypatch.delenv(COUNT_CACHE_ENV)
    assert CountCache().max_bytes == 256 * 2**20


@pytest.mark.parametrize("bad", ["lots", "-5", "nan", "inf"])
def test_a_bad_budget_is_one_clear_error(monkeypatch, bad):
    monkeypatch.setenv(COUNT_CACHE_ENV, bad)
    with pytest.raises(ValueError, match=f"SYNXRAY_COUNT_CACHE_MB must be a size in MiB >= 0.*{bad}"):
        _ = CountCache().max_bytes


def test_a_grid_larger_than_the_default_budget_stays_warm_with_a_larger_one(monkeypatch):
    # 12 views of 64 x 64 int32 counts = 196 kB: a 0.1 MiB budget keeps 6 of them, 1 MiB all;
    # a second volume of the same shape then renders every view from cached counts, and the
    # images equal uncached renders
    angles = [(float(x), float(y)) for x in (-40, -20, 0, 20, 40, 60) for y in (-10, 10)]
    vol_a, vol_b = synxray.head_phantom(40), synxray.head_phantom(40)[::-1].copy()
    kw = dict(backend="numba", detector_shape=(64, 64))
    ref = synxray.Projector(vol_b, cache_counts=False, **kw).sweep(angles).numpy()
    old = COUNT_CACHE._max_bytes
    try:
        for mib, hits in ((0.1, 0), (1.0, len(angles))):
            COUNT_CACHE.clear()
            COUNT_CACHE.max_bytes = int(mib * 2**20)
            synxray.Projector(vol_a, **kw).sweep(angles)
            got = synxray.Projector(vol_b, **kw).sweep(angles).numpy()
            assert COUNT_CACHE.hits == hits  # LRU over a cycle larger than the budget never hits
            assert np.array_equal(got, ref)
    finally:
        COUNT_CACHE.max_bytes = old
        COUNT_CACHE.clear()


def test_cli_names_a_bad_budget_and_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(COUNT_CACHE_ENV, "big")
    old = COUNT_CACHE._max_bytes
    COUNT_CACHE._max_bytes = None  # read the environment again, as a fresh process would
    try:
        code = main(["render", "phantom:32", "-o", str(tmp_path / "a.png"), "--backend", "numba"])
    finally:
        COUNT_CACHE._max_bytes = old
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "SYNXRAY_COUNT_CACHE_MB" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "a.png").exists()


@pytest.mark.parametrize("bad", ["inf", "-1", "0", "nan", "lots"])
def test_a_bad_memory_limit_is_one_clear_line_in_the_cli(tmp_path, monkeypatch, capsys, bad):
    # "inf" used to overflow int() and end the CLI with a traceback; a negative limit refused every render
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", bad)
    code = main(["render", "phantom:32", "-o", str(tmp_path / "a.png"), "--backend", "numba"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "SYNXRAY_MEMORY_LIMIT must be a number of bytes > 0" in err[0]
    assert not (tmp_path / "a.png").exists()
