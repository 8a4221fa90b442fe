"""The on-disk cache of compiled CasADi functions against CasADi's own evaluation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from minmpc import jitcache
from minmpc.model import QuadrotorModel


def _lin() -> ca.Function:
    m = QuadrotorModel()
    x, u = ca.SX.sym("x", 16), ca.SX.sym("u", 4)
    F = m.discrete(0.015, 1)(x, u)
    return ca.Function("lin_test", [x, u], [F, ca.densify(ca.jacobian(F, ca.vertcat(x, u)))])


def test_compiled_function_equals_the_interpreted_one_and_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("MINMPC_CACHE_DIR", str(tmp_path))
    fn = _lin()
    first = jitcache.compiled(fn)
    libs = sorted(tmp_path.glob("lin_test-*.so"))
    assert len(libs) == 1 and not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob("*.c"))
    mtime = libs[0].stat().st_mtime_ns
    again = jitcache.compiled(fn)  # a hit: nothing rebuilt
    assert sorted(tmp_path.glob("*.so")) == libs and libs[0].stat().st_mtime_ns == mtime
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(20):
        x = np.r_[rng.normal(0, 1, 3), rng.normal(0, 0.3, 3), rng.normal(0, 1, 6), rng.uniform(0.05, 0.08, 4)]
        u = rng.uniform(-0.12, 0.12, 4)
        for a, b in zip(fn(x, u), first(x, u)):
            worst = max(worst, float(np.max(np.abs(np.asarray(a) - np.asarray(b)))))
        for a, b in zip(first(x, u), again(x, u)):
            assert np.array_equal(np.asarray(a), np.asarray(b))
    print(f"compiled vs interpreted: max |diff| = {worst:.2e}")
    # the same expression graph in C at -O2 vs CasADi's virtual machine: rounding only (values are O(1..100))
    assert worst < 1e-11


def test_a_different_function_gets_its_own_entry(tmp_path, monkeypatch):
    monkeypatch.setenv("MINMPC_CACHE_DIR", str(tmp_path))
    x = ca.SX.sym("x")
    jitcache.compiled(ca.Function("lin_test", [x], [2 * x]))
    jitcache.compiled(ca.Function("lin_test", [x], [3 * x]))
    assert len(list(tmp_path.glob("lin_test-*.so"))) == 2
    assert float(jitcache.compiled(ca.Function("lin_test", [x], [3 * x]))(2.0)) == 6.0


def test_a_broken_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("MINMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "minmpc-no-such-compiler")
    x = ca.SX.sym("x")
    with pytest.raises(jitcache.JitBuildError, match="C compiler 'minmpc-no-such-compiler' not usable"):
        jitcache.compiled(ca.Function("lin_test", [x], [5 * x]))
    assert not list(tmp_path.iterdir())


def test_an_unwritable_cache_falls_back_to_a_scratch_folder(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("MINMPC_CACHE_DIR", str(blocker / "jit"))
    d = jitcache.cache_directory()
    assert d != blocker / "jit" and d.is_dir() and d.name.startswith("minmpc-jit-")
