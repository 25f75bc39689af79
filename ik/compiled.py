"""A CasADi Function called as generated C through ctypes, or through CasADi itself.

CasADi's Python call converts every NumPy argument to a DM (tens of microseconds each here),
which costs more than the IK step itself. The generated C, compiled once with the system C
compiler and cached by a hash of its source, is called through ctypes on preallocated
buffers (ctypes also releases the GIL during the call). Without a compiler the same Function
runs through CasADi, with the same buffers and results.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

CFLAGS = ("-O2", "-fPIC", "-shared")
# Generated code keeps its embedded QP solver's memory in static arrays (one slot): calls into
# one library must not overlap, and ctypes releases the GIL, so each library has a lock.
_LOCKS: dict[str, threading.Lock] = {}


def default_cache_dir() -> Path:
    """Where compiled solvers are kept: $UVTA_CACHE/ik, else the XDG cache, else ~/.cache."""
    root = os.environ.get("UVTA_CACHE")
    if root:
        return Path(root) / "ik"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return Path(xdg or Path.home() / ".cache") / "uvta" / "ik"


class BufferedFunction:
    """Evaluate one CasADi Function on fixed NumPy buffers: fill `inputs`, call, read `outputs`."""

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self.compiled = False

    def __call__(self) -> None:
        """Evaluate with the current `inputs` into `outputs`."""
        out = self.function.call([ca.DM(x) for x in self.inputs])
        for buf, value in zip(self.outputs, out, strict=True):
            buf[:] = value.nonzeros()


class CompiledFunction(BufferedFunction):
    """The same interface as `BufferedFunction`, running the Function's generated C."""

    def __init__(self, function: ca.Function, library: Path) -> None:
        super().__init__(function)
        self._lib = ctypes.CDLL(str(library))
        self._lock = _LOCKS.setdefault(str(library), threading.Lock())
        name = function.name()
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(self._lib, f"{name}_work")(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        getattr(self._lib, f"{name}_incref")()
        self._mem = getattr(self._lib, f"{name}_checkout")()
        self._arg = (ctypes.c_void_p * max(n_arg, 1))()
        self._res = (ctypes.c_void_p * max(n_res, 1))()
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        for i, buf in enumerate(self.inputs):
            self._arg[i] = buf.ctypes.data
        for i, buf in enumerate(self.outputs):
            self._res[i] = buf.ctypes.data
        self._fn = getattr(self._lib, name)
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._call_args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            self._iw.ctypes.data,
            self._w.ctypes.data,
            self._mem,
        )
        self.compiled = True

    def __call__(self) -> None:
        """Evaluate with the current `inputs` into `outputs`."""
        with self._lock:
            failed = self._fn(*self._call_args)
        if failed:
            raise RuntimeError(f"generated {self.function.name()} failed")


def casadi_library_flags(*static: str) -> tuple[str, ...]:
    """Compiler flags for generated code that embeds a solver shipped inside CasADi (daqp)."""
    root = Path(ca.__file__).parent
    flags = [f"-I{root / 'include'}"] + [f"-I{root / 'include' / s}" for s in static]
    for name in static:
        lib = root / f"lib{name}stat.a"
        if not lib.exists():
            raise FileNotFoundError(f"this CasADi build has no {lib.name}")
        flags.append(str(lib))
    return tuple(flags)


def compiler_available(compiler: str | None = None) -> bool:
    """Whether the C compiler (default $CC, else gcc) is on PATH."""
    return shutil.which(compiler or os.environ.get("CC") or "gcc") is not None


def compile_function(
    function: ca.Function,
    cache_dir: Path | None = None,
    compiler: str | None = None,
    extra: tuple[str, ...] = (),
) -> BufferedFunction | None:
    """The Function as compiled C, or None when there is no working C compiler for it.

    `extra` are flags after the source file (include paths, static libraries).
    """
    cc = compiler or os.environ.get("CC") or "gcc"
    if shutil.which(cc) is None:
        log.warning("no C compiler %r: the IK runs interpreted (slower)", cc)
        return None
    cache = cache_dir or default_cache_dir()
    try:
        library = _build(function, cache, cc, extra)
        return CompiledFunction(function, library)
    except (OSError, subprocess.SubprocessError, RuntimeError) as e:
        detail = getattr(e, "stderr", b"") or b""
        log.warning(
            "compiling %s failed (%s %s)", function.name(), e, detail.decode(errors="replace")[:200]
        )
        return None


def _build(function: ca.Function, cache: Path, cc: str, extra: tuple[str, ...]) -> Path:
    """Generate C, compile it once per source hash, return the shared library's path."""
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        src_name = f"{function.name()}.c"
        gen = ca.CodeGenerator(src_name, {"with_header": False})
        gen.add(function)
        gen.generate(tmp + os.sep)
        source = Path(tmp) / src_name
        key = hashlib.sha256(source.read_bytes() + " ".join((cc, *CFLAGS, *extra)).encode())
        library = cache / f"{function.name()}-{key.hexdigest()[:16]}.so"
        if library.exists():
            return library
        out = Path(tmp) / "lib.so"
        subprocess.run(
            [cc, *CFLAGS, "-o", str(out), str(source), *extra, "-lm"],
            check=True,
            capture_output=True,
            timeout=300,
        )
        os.replace(out, library)  # atomic: a concurrent build never sees half a library
    return library
