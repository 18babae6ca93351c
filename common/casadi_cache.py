"""Compile CasADi Functions to C once, cache the shared object on disk, call it fast.

``compile_cached(fun)`` names the shared object after a hash of ``fun``'s serialised
expression graph, the compiler flags and the CasADi version, generates C and builds it
with the system C compiler only when no such file exists yet, and loads it with
``casadi.external``. A
second start therefore skips compilation. Where no compiler is found, or compilation
fails, it warns once and returns ``fun`` itself (CasADi's virtual machine), which gives
the same numbers, only slower.

``FastFunction`` calls a Function through ``Function.buffer()`` with preallocated
numpy arrays, skipping the conversion to and from ``DM`` of the ordinary ``__call__``
(the cost of a small function's call is then mostly its own C; figures in
PERFORMANCE.md).

The cache directory is ``$SRPT_CACHE_DIR`` or ``~/.cache/srpt-teleop``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

DEFAULT_FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
FAST_FLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-semantic-interposition",
              "-fno-plt", "-fPIC", "-shared")
"""Flags that leave every floating-point operation as it is (no -ffast-math, no FMA
contraction: ``-ffp-contract=off``; x86-64's default target has no FMA, but GCC on aarch64
and clang on FMA targets would otherwise fuse multiplies and adds, and differently where
code is inlined) and let the compiler inline CasADi's small helpers (``casadi_sq``,
``casadi_fmax``: called through the PLT otherwise), call libm without PLT stubs, and
inline sqrt (no errno to set: CasADi never reads it). Results are those of
``DEFAULT_FLAGS``; speed-ups in PERFORMANCE.md. A compiler that rejects them gets
``DEFAULT_FLAGS`` instead."""
_warned = False


def cache_dir() -> Path:
    """The directory holding compiled shared objects (created on demand)."""
    root = os.environ.get("SRPT_CACHE_DIR") or Path.home() / ".cache" / "srpt-teleop"
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def find_compiler() -> str | None:
    """Path of a C compiler: ``$CC``, then cc, gcc, clang; None if there is none."""
    candidates = [os.environ.get("CC"), "cc", "gcc", "clang"]
    for name in candidates:
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _warn_once(message: str) -> None:
    global _warned
    if not _warned:
        warnings.warn(message, RuntimeWarning, stacklevel=3)
        _warned = True


def compile_cached(fun: ca.Function, key: str = "", flags: tuple[str, ...] = DEFAULT_FLAGS,
                   ) -> ca.Function:
    """Compiled (and cached) equivalent of ``fun``; ``fun`` itself if no compiler works.

    Parameters
    ----------
    fun : the Function to compile; its name names the C symbol.
    key : extra text mixed into the cache key (e.g. a parameter digest).
    flags : compiler flags; ``-fPIC -shared`` are needed for a loadable object.
    """
    if os.environ.get("SRPT_NO_COMPILE"):
        return fun
    name = fun.name()
    # The key hashes the serialised expression graph (faster than generating the C code,
    # which is only needed when the shared object is not in the cache yet).
    digest = hashlib.sha256(
        "\n".join([ca.__version__, " ".join(flags), key, fun.serialize()]).encode()
    ).hexdigest()[:20]
    so_path = cache_dir() / f"{name}_{digest}.so"
    if not so_path.exists():
        compiler = find_compiler()
        if compiler is None:
            _warn_once("no C compiler found: CasADi functions run interpreted (slower)")
            return fun
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(fun)
        code = gen.dump()
        with tempfile.TemporaryDirectory(dir=so_path.parent) as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(code)
            out = Path(tmp) / so_path.name
            proc = subprocess.run([compiler, *flags, str(src), "-o", str(out), "-lm"],
                                  capture_output=True, text=True)
            if proc.returncode != 0 and tuple(flags) != DEFAULT_FLAGS:
                return compile_cached(fun, key, DEFAULT_FLAGS)  # e.g. an unknown flag
            if proc.returncode != 0:
                _warn_once(f"compiling {name} failed, running interpreted: {proc.stderr[:500]}")
                return fun
            os.replace(out, so_path)  # atomic: concurrent starts never see a partial file
    return ca.external(name, str(so_path))


class FastFunction:
    """Call a dense-input CasADi Function through its buffer with numpy arrays.

    The returned arrays are views of internal buffers, overwritten by the next call:
    copy them if they must survive it. A caller that fills ``inputs`` in place itself
    calls ``evaluate()`` and reads ``outputs``.
    """

    def __init__(self, fun: ca.Function):
        self.fun = fun
        self._in = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        self._out = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        self._buf, self._eval = fun.buffer()
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))
        self.inputs: tuple[np.ndarray, ...] = tuple(self._in)
        """The input buffers (dense nonzeros, column-major), read by ``evaluate``."""
        self.outputs: tuple[np.ndarray, ...] = tuple(self._out)
        """The output buffers, written by ``evaluate``."""
        self.evaluate = self._eval
        """Evaluate the function on ``inputs`` into ``outputs``."""

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if len(args) != len(self._in):
            raise ValueError(f"{self.fun.name()} takes {len(self._in)} inputs, got {len(args)}")
        for dst, src in zip(self._in, args, strict=True):
            # as ``dst[:] = np.ravel(src)``; an array is assigned without the wrapper
            if type(src) is np.ndarray:
                dst[:] = src if src.ndim == 1 else src.ravel()
            else:
                dst[:] = np.ravel(src)
        self._eval()
        return self._out
