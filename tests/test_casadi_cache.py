"""Compiled-code cache: compile once, reuse, fall back to the interpreter."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import common.casadi_cache as cc


def _fun(name="sq"):
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [x * x + ca.sin(x)])


def test_compiles_once_and_reuses(tmp_path, monkeypatch):
    monkeypatch.setenv("SRPT_CACHE_DIR", str(tmp_path))
    f1 = cc.compile_cached(_fun())
    files = list(tmp_path.glob("sq_*.so"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime_ns

    def no_compiler():
        raise AssertionError("must not look for a compiler when cached")

    monkeypatch.setattr(cc, "find_compiler", no_compiler)
    f2 = cc.compile_cached(_fun())
    assert files[0].stat().st_mtime_ns == mtime
    a = np.array([0.1, -2.0, 3.0])
    expected = a * a + np.sin(a)
    np.testing.assert_allclose(cc.FastFunction(f1)(a)[0], expected, rtol=1e-14)
    np.testing.assert_allclose(cc.FastFunction(f2)(a)[0], expected, rtol=1e-14)


def test_falls_back_without_compiler(tmp_path, monkeypatch):
    monkeypatch.setenv("SRPT_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(cc, "find_compiler", lambda: None)
    monkeypatch.setattr(cc, "_warned", False)
    f = _fun("nocc")
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        g = cc.compile_cached(f)
    assert g is f
    assert not list(tmp_path.glob("*.so"))


def test_fast_function_checks_arity():
    fast = cc.FastFunction(_fun())
    with pytest.raises(ValueError, match="takes 1 inputs"):
        fast(np.zeros(3), np.zeros(3))


def test_fast_function_accepts_what_np_ravel_accepts():
    # inputs are copied as np.ravel(src) (C order): arrays of any shape, lists, scalars
    x, y = ca.SX.sym("x", 4), ca.SX.sym("y", 2)
    fast = cc.FastFunction(ca.Function("lin", [x, y], [x * 2.0, y + 1.0]))
    m = np.arange(4.0).reshape(2, 2)
    out = fast(m, [1, 2])
    np.testing.assert_array_equal(out[0], 2.0 * np.ravel(m))
    np.testing.assert_array_equal(out[1], [2.0, 3.0])
    np.testing.assert_array_equal(fast(np.arange(4), 5.0)[1], [6.0, 6.0])  # broadcast
    np.testing.assert_array_equal(fast(np.arange(8.0)[::2], np.array(1.0))[0], [0, 4, 8, 12])
    with pytest.raises(ValueError):
        fast(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError):
        fast(np.zeros((2, 3)), np.zeros(2))


def test_rejected_flags_fall_back_to_the_default_flags(tmp_path, monkeypatch):
    monkeypatch.setenv("SRPT_CACHE_DIR", str(tmp_path))
    f = _fun("badflag")
    g = cc.compile_cached(f, flags=("-fno-such-flag-here", "-fPIC", "-shared"))
    assert g is not f  # compiled after all, with DEFAULT_FLAGS
    a = np.array([0.1, 0.2, 0.3])
    np.testing.assert_allclose(cc.FastFunction(g)(a)[0], a * a + np.sin(a), rtol=1e-14)
