"""C code generation for CasADi functions, with an on-disk cache of compiled libraries.

A dense, single-input, single-output CasADi function (the NMPC's linearisation) is
generated as C, compiled with gcc once and cached under :func:`cache_dir` by a hash of the
generated source and the compiler flags; :class:`CompiledFunction` then calls it through
ctypes with preallocated buffers.  When no compiler works, :class:`VmFunction` evaluates
the same function on CasADi's virtual machine behind the same interface
(``f.inp[:] = ...; out = f()``).  :func:`load_function` picks one.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["cache_dir", "compile_function", "CompiledFunction", "VmFunction", "load_function"]

CFLAGS = ("-O2", "-fPIC", "-shared")
_COMPILE_TIMEOUT_S = 600


def cache_dir() -> Path:
    """Compile cache: ``$HUNT_GYM_CACHE`` or ``~/.cache/hunt_gym``."""
    root = os.environ.get("HUNT_GYM_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "hunt_gym"


class CompiledFunction:
    """A code-generated single-input, single-output, dense CasADi function called by ctypes.

    Bypasses CasADi's Python call path (tens of microseconds) with preallocated buffers:
    write the input into :attr:`inp`, call, read :attr:`out`.
    """

    def __init__(self, lib_path: Path, name: str, n_in: int, n_out: int):
        self.name = name
        self._lib = ctypes.CDLL(str(lib_path))
        self._fn = getattr(self._lib, name)
        work = getattr(self._lib, name + "_work")
        ci = ctypes.c_longlong
        sz_arg, sz_res, sz_iw, sz_w = ci(), ci(), ci(), ci()
        work(ctypes.byref(sz_arg), ctypes.byref(sz_res), ctypes.byref(sz_iw), ctypes.byref(sz_w))
        self.inp = np.zeros(n_in)
        self.out = np.zeros(n_out)
        self._iw = np.zeros(max(1, sz_iw.value), dtype=np.int64)
        self._w = np.zeros(max(1, sz_w.value))
        dptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (dptr * max(1, sz_arg.value))()
        self._res = (dptr * max(1, sz_res.value))()
        self._arg[0] = self.inp.ctypes.data_as(dptr)
        self._res[0] = self.out.ctypes.data_as(dptr)
        self._fn.argtypes = [ctypes.POINTER(dptr), ctypes.POINTER(dptr), ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._iw_p = self._iw.ctypes.data
        self._w_p = self._w.ctypes.data

    def __call__(self) -> np.ndarray:
        if self._fn(self._arg, self._res, self._iw_p, self._w_p, 0) != 0:
            raise RuntimeError(f"compiled function {self.name} returned an error")
        return self.out


class VmFunction:
    """The same function evaluated by CasADi's SX virtual machine (no compiler needed)."""

    def __init__(self, fn: ca.Function):
        self._fn = fn.expand() if fn.is_a("MXFunction") else fn
        self.inp = np.zeros(fn.size1_in(0))
        self.out = np.zeros(fn.size1_out(0))

    def __call__(self) -> np.ndarray:
        self.out[:] = np.asarray(self._fn(self.inp)).ravel()
        return self.out


def compile_function(fn: ca.Function) -> Path | None:
    """Generate C for ``fn`` and compile it once into :func:`cache_dir`.

    The cache key is a hash of the generated source and the compiler flags, so a changed
    function (model, grid, settings) never loads a stale library.  Returns ``None`` (and
    the caller uses the CasADi virtual machine) when no compiler is found or compiling
    fails.
    """
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        return None
    root = cache_dir()
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            src_name = f"{fn.name()}.c"
            cg = ca.CodeGenerator(src_name, {"with_header": False, "casadi_int": "long long int"})
            cg.add(fn)
            cg.generate(tmp + os.sep)
            src = Path(tmp) / src_name
            key = hashlib.sha256(src.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:16]
            lib = root / f"{fn.name()}_{key}.so"
            if lib.exists():
                return lib
            tmp_lib = Path(tmp) / (lib.name + ".tmp")
            subprocess.run(
                [gcc, *CFLAGS, "-o", str(tmp_lib), str(src)],
                check=True,
                capture_output=True,
                timeout=_COMPILE_TIMEOUT_S,
            )
            os.replace(tmp_lib, lib)  # atomic: concurrent builders never see half a file
        return lib
    except (OSError, subprocess.SubprocessError) as exc:
        warnings.warn(f"code generation of {fn.name()} failed ({exc}); using the CasADi virtual machine", stacklevel=2)
        return None


def load_function(fn: ca.Function, codegen: bool = True) -> CompiledFunction | VmFunction:
    """``fn`` compiled (cached) when ``codegen`` and a compiler work, else on the CasADi
    virtual machine; ``isinstance(result, CompiledFunction)`` says which."""
    lib = compile_function(fn) if codegen else None
    if lib is not None:
        try:
            return CompiledFunction(lib, fn.name(), fn.size1_in(0), fn.size1_out(0))
        except (OSError, AttributeError) as exc:  # unloadable cache entry
            warnings.warn(f"cannot load {lib} ({exc}); using the CasADi virtual machine", stacklevel=2)
    return VmFunction(fn)
