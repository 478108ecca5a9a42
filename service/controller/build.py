"""Compiler utilities of the controller's build: the compiler's identity and flags, the
tuning applied to generated C, a fixed C source of this package compiled once per text
(the native Newton loop), and :class:`CompiledFunction`, a generated function called
through ctypes.  The build steps themselves (describe, generate, compile, load) and the
cache keys are in :mod:`.pipeline`.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np

__all__ = ["CFLAGS", "CompilerUnavailable", "CompiledFunction", "compiler_flags",
           "compiler_version", "ensure_source_library", "tune_source"]

log = logging.getLogger(__name__)

CFLAGS = ("-O3", "-funroll-loops", "-fPIC", "-shared")
# x86-64-v3 (AVX2, FMA, BMI1/2, ...): the features /proc/cpuinfo must list before the
# compiler may target that level ("abm" is how Linux names LZCNT)
_X86_64_V3 = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "movbe", "xsave", "abm"})

# CasADi emits its dense product z += x y with the reduction index k innermost, striding
# through the column-major x.  Rewritten for the large constant matrices of the condensed
# form: eight columns of x at a time (outermost), each added into every column of z with a
# contiguous, vectorisable inner loop, so x is read once and z loaded and stored once per
# eight products (≈ 8× faster for a 576 × 64 matrix times 3 columns).  Every z[j, i] still
# sums x[j, k] y[k, i] one product at a time in the order k = 0, 1, ..., so the results are
# those of CasADi's loop; applied only where the known text is found.
_MTIMES_DENSE_OLD = """  } else {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }
  }"""
_MTIMES_DENSE_NEW = """  } else {
    for (k=0; k+8<=ncol_x; k+=8) {
      const casadi_real *x0 = x + k*nrow_x, *x1 = x0 + nrow_x, *x2 = x1 + nrow_x,
                        *x3 = x2 + nrow_x, *x4 = x3 + nrow_x, *x5 = x4 + nrow_x,
                        *x6 = x5 + nrow_x, *x7 = x6 + nrow_x;
      for (i=0; i<ncol_y; ++i) {
        const casadi_real* yi = y + k + i*ncol_x;
        casadi_real y0 = yi[0], y1 = yi[1], y2 = yi[2], y3 = yi[3], y4 = yi[4], y5 = yi[5],
                    y6 = yi[6], y7 = yi[7];
        casadi_real* zi = z + i*nrow_x;
        for (j=0; j<nrow_x; ++j) {
          zi[j] = (((((((zi[j] + x0[j]*y0) + x1[j]*y1) + x2[j]*y2) + x3[j]*y3) + x4[j]*y4)
                   + x5[j]*y5) + x6[j]*y6) + x7[j]*y7;
        }
      }
    }
    for (; k<ncol_x; ++k) {
      const casadi_real* xk = x + k*nrow_x;
      for (i=0; i<ncol_y; ++i) {
        casadi_real yk = y[k + i*ncol_x];
        casadi_real* zi = z + i*nrow_x;
        for (j=0; j<nrow_x; ++j) zi[j] += xk[j] * yk;
      }
    }
  }"""


def tune_source(path: Path) -> None:
    """Rewrite CasADi's dense product in generated C at `path` into its faster loop order."""
    text = path.read_text()
    if _MTIMES_DENSE_OLD in text:
        path.write_text(text.replace(_MTIMES_DENSE_OLD, _MTIMES_DENSE_NEW))
    elif "casadi_mtimes_dense" in text:
        log.info("generated code of %s: dense product not in the expected form; left as is", path.name)


class CompilerUnavailable(RuntimeError):
    """No working C compiler: callers fall back to uncompiled CasADi functions."""


@functools.lru_cache(maxsize=8)
def compiler_version(compiler: str) -> str:
    """First line of ``<compiler> --version``; raises :class:`CompilerUnavailable`."""
    exe = shutil.which(compiler)
    if exe is None:
        raise CompilerUnavailable(f"C compiler {compiler!r} not found on PATH")
    try:
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as e:
        raise CompilerUnavailable(f"C compiler {compiler!r} does not run: {e}") from None
    if out.returncode != 0:
        raise CompilerUnavailable(f"C compiler {compiler!r} --version failed: {out.stderr.strip()}")
    return out.stdout.splitlines()[0].strip() if out.stdout else exe


def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return frozenset(line.partition(":")[2].split())


@functools.lru_cache(maxsize=8)
def compiler_flags(compiler: str, isa: str = "auto") -> tuple[str, ...]:
    """The flags the generated code is compiled with.

    ``isa="baseline"``: :data:`CFLAGS`, code for any CPU of the architecture.  ``"auto"``:
    on an x86-64 CPU that has every x86-64-v3 feature, and a compiler that accepts
    ``-march=x86-64-v3``, that level is added (AVX2/FMA products: the exact Hessian ≈ 30 %
    faster on the R2R model); otherwise baseline.  The flags are part of every cache key, so a
    CPU without those features never loads such a library: it builds its own.
    """
    if isa not in ("auto", "baseline"):
        raise ValueError(f"isa must be 'auto' or 'baseline', got {isa!r}")
    if isa == "baseline" or platform.machine().lower() not in ("x86_64", "amd64"):
        return CFLAGS
    if not _X86_64_V3 <= _cpu_flags():
        return CFLAGS
    exe = shutil.which(compiler)
    if exe is None:
        return CFLAGS
    try:
        r = subprocess.run([exe, "-march=x86-64-v3", "-x", "c", "-c", os.devnull, "-o", os.devnull],
                           capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return CFLAGS
    return (*CFLAGS, "-march=x86-64-v3") if r.returncode == 0 else CFLAGS


def ensure_source_library(root: Path, source: Path, compiler: str,
                          flags: tuple[str, ...] = CFLAGS) -> Path:
    """Compile a fixed C source of this package (e.g. the native Newton loop) once per
    source text, compiler and flags: ``<root>/<stem>-<hash>/<stem>.so``."""
    try:
        text = source.read_bytes()
    except OSError as e:
        raise CompilerUnavailable(f"C source {source} not readable: {e}") from None
    cc_id = compiler_version(compiler)
    h = hashlib.sha256(text + cc_id.encode() + " ".join(flags).encode()).hexdigest()[:20]
    directory = root / f"{source.stem}-{h}"
    so = directory / f"{source.stem}.so"
    if so.is_file():
        return so
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f"{source.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.so"
    cmd = [shutil.which(compiler) or compiler, *flags, str(source), "-o", str(tmp), "-lm"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as e:
        raise CompilerUnavailable(f"compiling {source.name}: {e}") from None
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise CompilerUnavailable(f"compiling {source.name} failed: {r.stderr.strip()[-2000:]}")
    os.replace(tmp, so)
    return so


_casadi_int = ctypes.c_longlong
_PTR = ctypes.POINTER(ctypes.c_double)


class CompiledFunction:
    """One generated CasADi function in a loaded library, called through ctypes.

    Dense inputs and outputs only.  An instance owns its work arrays, so it is NOT
    thread-safe; the generated code itself is reentrant, so give each thread its own
    instance (:meth:`clone`) over the same library.
    """

    def __init__(self, lib: ctypes.CDLL, name: str, in_sizes: list[int], out_sizes: list[int]) -> None:
        self._lib, self._name = lib, name
        self._in_sizes, self._out_sizes = list(in_sizes), list(out_sizes)
        self._fn = getattr(lib, name)
        self._fn.restype = ctypes.c_int
        work = getattr(lib, f"{name}_work")
        sz = [_casadi_int() for _ in range(4)]
        if work(*[ctypes.byref(s) for s in sz]) != 0:
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sz)
        self.n_arg, self.n_res = n_arg, n_res
        self.inputs = [np.zeros(n) for n in in_sizes]
        self.outputs = [np.zeros(n) for n in out_sizes]
        self._arg = (ctypes.c_void_p * max(n_arg, len(in_sizes)))()
        self._res = (ctypes.c_void_p * max(n_res, len(out_sizes)))()
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data
        for i, a in enumerate(self.outputs):
            self._res[i] = a.ctypes.data
        self._iw = (_casadi_int * n_iw)()
        self._w = (ctypes.c_double * n_w)()
        self._pointers = (ctypes.cast(self._fn, ctypes.c_void_p).value,
                          ctypes.addressof(self._iw), ctypes.addressof(self._w))

    @property
    def pointers(self) -> tuple[int, int, int]:
        """(function, iw, w) addresses, for native code calling this function directly
        (fixed for the instance's life: its work arrays never move)."""
        return self._pointers

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """Evaluate; returns the output buffers (overwritten by the next call)."""
        for buf, a in zip(self.inputs, args, strict=True):
            buf[:] = a
        if self._fn(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise RuntimeError(f"{self._name}: evaluation failed")
        return self.outputs

    def clone(self) -> CompiledFunction:
        return CompiledFunction(self._lib, self._name, self._in_sizes, self._out_sizes)
