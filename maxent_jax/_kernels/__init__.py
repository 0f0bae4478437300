"""Native CPU kernels, built from the C++ sources beside this file with the system's compiler.

Why: XLA:CPU runs reverse mode of a per-action soft backup as ~17 loops over the states per step
(benchmarks/README.md, round 5); ``soft_backup.cc`` does the same arithmetic in one pass. Each
kernel is the CPU lowering of a JAX primitive (``maxent_jax/_backup.py``, ``maxent_jax/_push.py``)
whose jnp computation stays its reference and its lowering on other backends and wherever the
kernel cannot run. They run in chunks of states on XLA's CPU threads (``MAXENT_JAX_THREADS`` caps
them; rounds 7 and 8).

The library is compiled at first use (~15-16 s on a 2-core AMD EPYC, in two compiler processes
at once; docs/api.md) into a cache directory (``$MAXENT_JAX_CACHE``, else
``$XDG_CACHE_HOME/maxent_jax`` or ``~/.cache/maxent_jax``) under a name that hashes the source,
the compiler's flags, jaxlib's version and this CPU's instruction-set flags, so a changed machine
or source builds a fresh copy; processes that need it at once (pytest-xdist's workers) build it once,
the others waiting on a lock beside it. ``MAXENT_JAX_NATIVE=0`` turns the kernels off; without a C++
compiler they are off with one warning, and every result is the same, computed by XLA.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Optional

SOURCE = Path(__file__).with_name("soft_backup.cc")
FLAGS = ("-O3", "-march=native", "-std=c++17", "-fno-math-errno", "-fPIC", "-w")
# The source compiles as one object per dtype, in parallel processes, linked into one library
# (on a 2-core AMD EPYC ~15-16 s, where one compiler process takes ~22 s: docs/api.md).
PARTS = ("-DMJ_DTYPE_F32", "-DMJ_DTYPE_F64")
TARGETS = {(kind, dtype): f"Mj{name}{dtype.upper()}"
           for kind, name in (("value", "SoftBackupValue"), ("vjp", "SoftBackupVjp"),
                              ("policy", "SoftBackupPolicy"), ("push", "Push"))
           for dtype in ("f32", "f64")}


def enabled() -> bool:
    """False when ``MAXENT_JAX_NATIVE`` is ``0`` (read at each lowering, so tests can flip it)."""
    return os.environ.get("MAXENT_JAX_NATIVE", "1") != "0"


def threads() -> int:
    """The most threads a native kernel that runs in chunks may use, the caller's included:
    ``MAXENT_JAX_THREADS`` (read at each lowering), 0 (the default) for all of XLA's CPU pool."""
    value = os.environ.get("MAXENT_JAX_THREADS", "0")
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"MAXENT_JAX_THREADS must be a whole number >= 0 (0: all of XLA's threads), got {value!r}")
    return n


def compiler() -> Optional[str]:
    """The C++ compiler the kernels are built with: ``$CXX``, else ``c++`` or ``g++`` on the PATH."""
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")


def available() -> bool:
    """Whether the kernels can run here: on, ``jax.ffi`` present, and a compiler found (the build
    itself happens at first use, and a failed one falls back to XLA with a warning)."""
    import jax

    return enabled() and hasattr(jax, "ffi") and compiler() is not None


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return platform.processor()


def _cache_dir() -> Path:
    root = os.environ.get("MAXENT_JAX_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "maxent_jax"


@contextlib.contextmanager
def _exclusive(path: Path):
    """Holds an exclusive lock on ``path`` (POSIX ``flock``); where there is none, no lock: each
    process then builds a complete library under its own temporary name."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _build(compiler: str) -> Path:
    import jax
    import jaxlib

    key = hashlib.sha256("\n".join([SOURCE.read_text(), " ".join(FLAGS + PARTS), compiler, jaxlib.__version__,
                                    platform.machine(), _cpu_flags()]).encode()).hexdigest()[:16]
    out = _cache_dir() / f"soft_backup-{key}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(out.with_suffix(".lock")):
        if out.exists():  # built by another process while this one waited
            return out
        # Built under a temporary name and renamed, so a library under the final name is complete.
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            objects = [os.path.join(tmp, f"part{i}.o") for i in range(len(PARTS))]
            compiles = [subprocess.Popen([compiler, *FLAGS, part, "-I", jax.ffi.include_dir(), "-c", str(SOURCE),
                                          "-o", obj], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                        for part, obj in zip(PARTS, objects)]
            failed = None
            for p in compiles:
                stdout, stderr = p.communicate()
                if p.returncode != 0 and failed is None:
                    failed = subprocess.CalledProcessError(p.returncode, p.args, stdout, stderr)
            if failed is not None:
                raise failed
            library = os.path.join(tmp, out.name)
            subprocess.run([compiler, "-shared", *objects, "-o", library], check=True, capture_output=True, text=True)
            os.replace(library, out)
    return out


@functools.lru_cache(maxsize=None)
def targets() -> Optional[dict]:
    """``{(kind, dtype): FFI target}`` (kind ``"value"``, ``"vjp"``, ``"policy"`` or ``"push"``, dtype
    ``"f32"`` or ``"f64"``) of the native kernels (the soft backup's and the forward step's),
    registered with XLA on CPU; None (after one warning) when they cannot be built."""
    import jax

    cxx = compiler()
    if cxx is None or not hasattr(jax, "ffi"):
        why = "no C++ compiler found" if cxx is None else f"jax {jax.__version__} has no jax.ffi"
        warnings.warn(f"maxent_jax: {why}, so the native CPU soft-backup kernels are off and XLA computes "
                      "the same results more slowly (set CXX, or MAXENT_JAX_NATIVE=0 to silence this)",
                      RuntimeWarning, stacklevel=2)
        return None
    try:
        lib = ctypes.cdll.LoadLibrary(str(_build(cxx)))
        for symbol in TARGETS.values():
            jax.ffi.register_ffi_target(symbol, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except Exception as e:  # a failed build, load or registration: XLA's path stays correct
        detail = getattr(e, "stderr", "") or repr(e)
        warnings.warn(f"maxent_jax: building the native CPU soft-backup kernels failed, so XLA computes the "
                      f"same results more slowly: {detail[-2000:]}", RuntimeWarning, stacklevel=2)
        return None
    return dict(TARGETS)
