"""Native CPU kernels, built from the C++ sources beside this file with the system's compiler.

Why: XLA:CPU runs reverse mode of a per-action soft backup as ~17 loops over the states per step
(benchmarks/hotspots.py); ``soft_backup.cc`` does the same arithmetic in one pass. Each
kernel is the CPU lowering of a JAX primitive (``maxent_jax/_backup.py``, ``maxent_jax/_push.py``)
whose jnp computation stays its reference and its lowering on other backends, under
``jax.export`` and wherever the kernel cannot run. They run in chunks of states on XLA's CPU
threads (``MAXENT_JAX_THREADS`` caps them).

The library is compiled at first use (once per machine and compiler; the time is in
docs/api.md) into a cache directory (``$MAXENT_JAX_CACHE``, else ``$XDG_CACHE_HOME/maxent_jax`` or
``~/.cache/maxent_jax``; a temporary one where that is not writable) under a name that hashes the
source, the flags, the compiler's version, what ``-march=native`` (``-mcpu=native``) resolves to
for this CPU and jaxlib's version, so a changed machine, compiler or source builds a fresh copy.
Processes that need it at once (pytest-xdist's workers) build it once, the others waiting on a
lock beside it. A new library is run once on tiny problems in a child process before it is used
(a crash or an illegal instruction there falls back instead of killing the caller). A failed
build is recorded beside it (``.failed``, the compiler's output), so later processes do not
retry it. ``MAXENT_JAX_NATIVE=0`` turns the kernels off; without a working compiler they are off
with one warning, and every result is the same, computed by XLA.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Optional

SOURCE = Path(__file__).with_name("soft_backup.cc")
# The -march / -mcpu flag is chosen per compiler and machine (_arch_flags).
FLAGS = ("-O3", "-std=c++17", "-fno-math-errno", "-fPIC", "-w")
# The source compiles as one object per dtype, in parallel processes, linked into one library
# (on a 2-core AMD EPYC ~15-16 s, where one compiler process takes ~22 s: docs/api.md).
PARTS = ("-DMJ_DTYPE_F32", "-DMJ_DTYPE_F64")
TARGETS = {
    (kind, dtype): f"Mj{name}{dtype.upper()}"
    for kind, name in (
        ("value", "SoftBackupValue"),
        ("vjp", "SoftBackupVjp"),
        ("tangent", "SoftBackupVjpTangent"),
        ("policy", "SoftBackupPolicy"),
        ("push", "Push"),
    )
    for dtype in ("f32", "f64")
}

# Set only in the child that tests a freshly built library: load exactly this file (no build,
# no cache, no smoke test of its own).
_LIBRARY_VAR = "_MAXENT_JAX_KERNEL_LIBRARY"
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[1])  # .../maxent_jax
_SMOKE_TIMEOUT_S = 600
_PROBE_TIMEOUT_S = 60


def enabled() -> bool:
    """False when ``MAXENT_JAX_NATIVE`` is ``0`` (read at each lowering, so tests can flip it)."""
    return os.environ.get("MAXENT_JAX_NATIVE", "1") != "0"


def lowering_enabled(ctx) -> bool:
    """Whether a lowering rule may emit a native kernel for ``ctx`` (a ``mlir.LoweringRuleContext``):
    the kernels are on and the program is not lowered for ``jax.export``. An exported program
    must run where this process's library does not exist (and jax.export refuses custom calls
    without a compatibility guarantee), so it keeps the jnp lowering. Where jax's context has no
    export flag, the program counts as not exported."""
    if not enabled():
        return False
    params = getattr(getattr(ctx, "module_context", None), "lowering_parameters", None)
    return not bool(getattr(params, "for_export", False))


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


def _command() -> Optional[list]:
    """The compiler as an argument list: ``$CXX`` split as a shell would (``CXX="ccache g++"``),
    else ``c++`` or ``g++`` on the PATH; None when its program is not found."""
    cxx = os.environ.get("CXX", "").strip()
    if cxx:
        try:
            words = shlex.split(cxx)
        except ValueError:
            return None
        return words if words and shutil.which(words[0]) else None
    found = shutil.which("c++") or shutil.which("g++")
    return [found] if found else None


def compiler() -> Optional[str]:
    """The C++ compiler the kernels are built with, as a command line: ``$CXX`` (which may hold
    several words, e.g. ``ccache g++``), else ``c++`` or ``g++`` on the PATH; None when that
    program is not found."""
    command = _command()
    return None if command is None else shlex.join(command)


def available() -> bool:
    """Whether the kernels can run here: on, ``jax.ffi`` present, and a compiler found (the build
    itself happens at first use, and a failed one falls back to XLA with a warning)."""
    import jax

    return enabled() and hasattr(jax, "ffi") and compiler() is not None


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _run(args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=_PROBE_TIMEOUT_S, **kwargs
    )


def _accepts(command: tuple, flag: str) -> bool:
    """Whether the compiler takes ``flag`` on an empty file without a word of complaint (gcc on
    x86 takes ``-mcpu=native`` with a deprecation warning; clang rejects ``-march=native`` on
    some targets)."""
    try:
        p = _run([*command, flag, "-x", "c++", "-c", os.devnull, "-o", os.devnull])
    except (OSError, subprocess.SubprocessError):
        return False
    return p.returncode == 0 and "warning" not in p.stderr.lower()


def _resolved_arch(driver_output: str) -> str:
    """What a native arch flag resolved to, from the compiler driver's ``-###`` output: gcc
    spells it out on its cc1plus line (``-march=znver3 -mavx2 ... --param l2-cache-size=1024``),
    clang on its ``-cc1`` line (``-target-cpu znver3 -target-feature +avx2 ...``). Empty where
    neither appears (an unknown compiler, or one that passes ``native`` through unresolved)."""
    words = []
    for line in driver_output.splitlines():
        if "cc1" not in line:
            continue
        try:
            tokens = shlex.split(line)
        except ValueError:
            tokens = line.split()
        for i, token in enumerate(tokens):
            if token in ("-target-cpu", "-target-feature", "-tune-cpu", "--param") and i + 1 < len(tokens):
                words.append(f"{token} {tokens[i + 1]}")
            elif token.startswith(("-march=", "-mtune=", "-mcpu=")) or (token.startswith("-m") and "=" not in token):
                words.append(token)
    if any(w.endswith(("=native", " native")) for w in words):
        return ""
    return " ".join(words)


@functools.lru_cache(maxsize=None)
def _arch_flags(command: tuple) -> tuple:
    """``(flags, description)``: the native arch flag this compiler accepts (``-mcpu=native``
    first on Arm, where gcc has no ``-march=native``; ``-march=native`` first elsewhere) and what
    it resolves to for this CPU, the part of the cache key that tells CPUs apart; no flag (a
    portable build) where the compiler accepts neither."""
    arm = platform.machine().lower().startswith(("aarch64", "arm"))
    for flag in ("-mcpu=native", "-march=native") if arm else ("-march=native", "-mcpu=native"):
        if not _accepts(command, flag):
            continue
        try:
            out = _run([*command, "-###", flag, "-x", "c++", "-c", os.devnull, "-o", os.devnull])
            resolved = _resolved_arch(out.stderr + out.stdout)
        except (OSError, subprocess.SubprocessError):
            resolved = ""
        # A compiler that does not say what native means: this CPU's own description stands in.
        return (flag,), f"{flag}: {resolved or _cpu_flags()}"
    return (), "portable"


@functools.lru_cache(maxsize=None)
def _version(command: tuple) -> str:
    try:
        p = _run([*command, "--version"])
        return (p.stdout or p.stderr).strip()
    except (OSError, subprocess.SubprocessError) as e:
        return f"unknown ({e!r})"


def _extra_flags() -> list:
    """``MAXENT_JAX_CXXFLAGS``: flags appended to the compile and link commands (after the
    defaults, so ``-O1`` overrides ``-O3``), part of the cache key; benchmarks/sanitize.py builds
    with ``-fsanitize=address,undefined`` this way."""
    value = os.environ.get("MAXENT_JAX_CXXFLAGS", "")
    try:
        return shlex.split(value)
    except ValueError as e:
        raise _BuildFailure("config", f"MAXENT_JAX_CXXFLAGS={value!r} does not split into words ({e})") from None


def _cache_dir() -> Path:
    root = os.environ.get("MAXENT_JAX_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "maxent_jax"


class _BuildFailure(Exception):
    """Why the kernels are off: ``kind`` is ``"compiler"`` (none found), ``"cache"`` (nowhere
    writable), ``"compile"`` (the compiler or linker failed), ``"smoke"`` (the built library
    failed its test run), ``"recorded"`` (an earlier process's failure) or ``"config"``."""

    def __init__(self, kind: str, detail: str, *, command=None, cache=None, marker=None):
        super().__init__(detail)
        self.kind, self.detail, self.command, self.cache, self.marker = kind, detail, command, cache, marker


def _writable(directory: Path) -> Optional[OSError]:
    """None where files can be created in ``directory`` (made if missing), else the error."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".write-test-"):
            pass
    except OSError as e:
        return e
    return None


def _temporary_cache() -> Path:
    """A per-user directory under the system's temporary one, reused by this user's later
    processes; a fresh private one where that name is taken by someone else or open to others
    (so no other user can plant a library there)."""
    uid = getattr(os, "getuid", lambda: 0)()
    path = Path(tempfile.gettempdir()) / f"maxent_jax-{uid}"
    try:
        path.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(path)
        if not os.path.isdir(path) or os.path.islink(path) or st.st_uid != uid or st.st_mode & 0o022:
            raise PermissionError(f"{path} is not this user's private directory")
        if _writable(path) is not None:
            raise PermissionError(f"{path} is not writable")
        return path
    except OSError:
        return Path(tempfile.mkdtemp(prefix="maxent_jax-"))  # raises OSError where nothing is writable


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


def _note(message: str) -> None:
    """One line on stderr, which a user sees by default (logging's INFO would not be shown)."""
    try:
        print(message, file=sys.stderr, flush=True)
    except Exception:  # a closed or broken stderr must not break the caller's program
        pass


def _user_stacklevel() -> int:
    """The ``stacklevel`` for a warning issued by :func:`_warn` that names the first frame outside
    maxent_jax and jax (the user's line that called, jitted or lowered the computation)."""
    internal = tuple(
        os.path.dirname(os.path.abspath(m.__file__)) + os.sep
        for m in (sys.modules.get("jax"), sys.modules.get("jaxlib"))
        if m and getattr(m, "__file__", None)
    )
    internal += (_PACKAGE_ROOT + os.sep,)
    frame, level = sys._getframe(1), 1  # _warn's frame: stacklevel 1 of its warnings.warn
    while frame is not None:
        name = frame.f_code.co_filename
        if not (os.path.abspath(name).startswith(internal) or name.endswith(("contextlib.py", "functools.py"))):
            return level
        frame, level = frame.f_back, level + 1
    return 2


def _warn(message: str) -> None:
    """A RuntimeWarning pointing at the user's code; where warnings are errors (``python -W
    error``, pytest's ``-W error``), the same text on stderr instead: it is raised inside a
    lowering rule, and an exception there would break the user's ``jit`` rather than fall back."""
    try:
        warnings.warn(message, RuntimeWarning, stacklevel=_user_stacklevel())
    except Exception:
        _note(f"{message} [printed, not raised: warnings are errors in this process]")


def _marker_text(command, stderr: str) -> str:
    return f"$ {shlex.join(command)}\n{stderr}"


def _failure_message(e: _BuildFailure) -> str:
    head = "maxent_jax: building the native CPU soft-backup kernels failed"
    slow = "XLA computes the same results more slowly"
    off = "MAXENT_JAX_NATIVE=0 turns the kernels off and silences this"
    if e.kind == "compiler":
        return f"{head}: no C++ compiler found ({e.detail}), so {slow}. Set CXX to a C++17 compiler, or {off}."
    if e.kind == "cache":
        return (
            f"{head}: no writable cache directory ({e.detail}), so {slow}. Set MAXENT_JAX_CACHE to a "
            f"writable directory, or {off}."
        )
    if e.kind == "config":
        return f"{head}: {e.detail}, so {slow}. Fix that variable, or {off}."
    what = {
        "compile": "the compiler failed",
        "smoke": "the built library failed its test run",
        "recorded": "an earlier process's build failed",
    }[e.kind]
    retry = (
        f"The failure is recorded in {e.marker}, so later processes skip the build: delete that file "
        "to retry (a changed source, compiler, CXX or MAXENT_JAX_CXXFLAGS builds afresh)."
    )
    return (
        f"{head} ({what}: {e.detail}), so {slow}. Compiler: {shlex.join(e.command)}; cache: {e.cache}. {retry} "
        f"Set CXX to another compiler, MAXENT_JAX_CACHE to another directory, or {off}."
    )


def _tail(text: str, n: int = 1500) -> str:
    text = text.strip()
    return text if len(text) <= n else "..." + text[-n:]


def _describe_exit(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit status {returncode}"


def _library() -> Path:
    """The path of a built, tested library for this source, compiler and CPU: from the cache, or
    built now. Raises :class:`_BuildFailure`."""
    import jaxlib

    command = _command()
    if command is None:
        cxx = os.environ.get("CXX", "").strip()
        raise _BuildFailure(
            "compiler",
            f"CXX={cxx!r} names no program on the PATH"
            if cxx
            else "CXX is unset and neither c++ nor g++ is on the PATH",
        )
    arch, resolved = _arch_flags(tuple(command))
    flags = [*FLAGS, *arch, *_extra_flags()]
    key = hashlib.sha256(
        "\n".join(
            [
                SOURCE.read_text(),
                shlex.join(flags),
                " ".join(PARTS),
                shlex.join(command),
                _version(tuple(command)),
                resolved,
                jaxlib.__version__,
                platform.machine(),
            ]
        ).encode()
    ).hexdigest()[:16]
    name = f"soft_backup-{key}"
    root = _cache_dir()
    if (root / f"{name}.so").exists():  # a read-only cache with the library in it is fine
        return root / f"{name}.so"
    directory = root
    error = _writable(root)
    if error is not None:
        try:
            directory = _temporary_cache()
        except OSError as again:
            raise _BuildFailure(
                "cache",
                f"{root}: {error.strerror or error}; the temporary directory "
                f"{tempfile.gettempdir()}: {again.strerror or again}",
            ) from None
        _note(
            f"maxent_jax: the kernel cache {root} is not writable ({error.strerror or error}); using {directory} "
            "instead (set MAXENT_JAX_CACHE to a writable directory to keep the kernels between sessions)"
        )
    out, marker = directory / f"{name}.so", directory / f"{name}.failed"

    def failed(kind, detail, stderr):
        with contextlib.suppress(OSError):
            marker.write_text(stderr)
        return _BuildFailure(kind, detail, command=command, cache=directory, marker=marker)

    def recorded():
        with contextlib.suppress(OSError):
            lines = [line for line in marker.read_text().splitlines() if line.strip()]
            return _BuildFailure(
                "recorded", _tail(" | ".join(lines[:6]), 600), command=command, cache=directory, marker=marker
            )
        return None

    def existing():
        if out.exists():
            return out
        if marker.exists() and (failure := recorded()) is not None:
            raise failure
        return None

    if existing() is not None:
        return out
    try:
        return _build_locked(command, flags, directory, out, existing, failed)
    except OSError as e:  # the lock or the temporary directory: a full or read-only disk
        raise _BuildFailure("cache", f"{directory}: {e.strerror or e}") from None


def _build_locked(command, flags, directory: Path, out: Path, existing, failed) -> Path:
    import jax

    with _exclusive(out.with_suffix(".lock")):
        if existing() is not None:  # built by another process while this one waited
            return out
        _note(
            f"maxent_jax: building the native CPU kernels with {shlex.join(command)} into {directory} "
            "(once per machine and compiler, ~30 s; MAXENT_JAX_NATIVE=0 skips them)"
        )
        # Built under a temporary name and renamed, so a library under the final name is complete.
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            objects = [os.path.join(tmp, f"part{i}.o") for i in range(len(PARTS))]
            args = [
                [*command, *flags, part, "-I", jax.ffi.include_dir(), "-c", str(SOURCE), "-o", obj]
                for part, obj in zip(PARTS, objects)
            ]
            try:
                compiles = [
                    subprocess.Popen(a, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for a in args
                ]
            except OSError as e:
                raise failed(
                    "compile", f"{shlex.join(command)} could not be run: {e}", _marker_text(args[0], repr(e))
                ) from None
            results = []
            for a, p in zip(args, compiles):
                stdout, stderr = p.communicate()
                results.append((a, p.returncode, stdout, stderr))
            for a, rc, stdout, stderr in results:
                if rc != 0:
                    raise failed(
                        "compile",
                        f"{_describe_exit(rc)}: {_tail(stderr or stdout, 800)}",
                        _marker_text(a, stderr + stdout),
                    )
            library = os.path.join(tmp, out.name)
            link = [*command, "-shared", *flags, *objects, "-o", library]
            p = subprocess.run(link, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            if p.returncode != 0:
                raise failed(
                    "compile",
                    f"linking: {_describe_exit(p.returncode)}: {_tail(p.stderr or p.stdout, 800)}",
                    _marker_text(link, p.stderr + p.stdout),
                )
            problem = _smoke(library)
            if problem is not None:
                raise failed("smoke", _tail(problem, 800), problem)
            os.replace(library, out)
    return out


def _smoke_env(library) -> dict:
    env = dict(os.environ, MAXENT_JAX_NATIVE="1", JAX_PLATFORMS="cpu")
    env.pop("PYTHONWARNINGS", None)  # "error" would fail the test on any library's deprecation warning
    env[_LIBRARY_VAR] = str(library)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(_PACKAGE_ROOT).parent), env.get("PYTHONPATH")) if p)
    # The test compiles a few small XLA programs; LLVM's optimisations cost most of that time and
    # change nothing the test checks (the kernels are not XLA's code). A user's own setting stays.
    flags = env.get("XLA_FLAGS", "")
    for flag, value in (("--xla_backend_optimization_level", "0"), ("--xla_cpu_use_fusion_emitters", "false")):
        if flag not in flags and (flag != "--xla_cpu_use_fusion_emitters" or _jaxlib_at_least(0, 7)):
            flags = f"{flags} {flag}={value}".strip()
    env["XLA_FLAGS"] = flags
    return env


def _jaxlib_at_least(*version) -> bool:
    from jaxlib.version import __version__

    return tuple(int(p) for p in __version__.split(".")[:2]) >= version


def _smoke(library) -> Optional[str]:
    """Runs the library at ``library`` once in a child process (``maxent_jax/_kernels/_smoke.py``): None where
    its results match XLA's, else what went wrong (a crash, an illegal instruction, a mismatch)."""
    try:
        p = subprocess.run(
            [sys.executable, "-c", "from maxent_jax._kernels._smoke import main; main()"],
            env=_smoke_env(library),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            timeout=_SMOKE_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        return f"its test run took more than {_SMOKE_TIMEOUT_S} s"
    except OSError as e:
        return f"its test run could not start: {e}"
    if p.returncode != 0:
        return f"its test run ended with {_describe_exit(p.returncode)}: {_tail(p.stderr or p.stdout, 1200)}"
    return None


@functools.lru_cache(maxsize=None)
def targets() -> Optional[dict]:
    """``{(kind, dtype): FFI target}`` (kind ``"value"``, ``"vjp"``, ``"tangent"``, ``"policy"`` or ``"push"``, dtype
    ``"f32"`` or ``"f64"``) of the native kernels (the soft backup's and the forward step's),
    registered with XLA on CPU; None (after one warning) when they cannot be built."""
    import jax

    if not hasattr(jax, "ffi"):
        _warn(
            f"maxent_jax: jax {jax.__version__} has no jax.ffi, so the native CPU soft-backup kernels are off "
            "and XLA computes the same results more slowly (MAXENT_JAX_NATIVE=0 silences this)"
        )
        return None
    try:
        path = os.environ.get(_LIBRARY_VAR) or _library()
        lib = ctypes.cdll.LoadLibrary(str(path))
        for symbol in TARGETS.values():
            jax.ffi.register_ffi_target(symbol, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except _BuildFailure as e:
        _warn(_failure_message(e))
        return None
    except Exception as e:  # a failed load or registration: XLA's path stays correct
        _warn(
            f"maxent_jax: building the native CPU soft-backup kernels failed (loading the library: {e!r}), so "
            f"XLA computes the same results more slowly. Delete the library in {_cache_dir()} to rebuild it, "
            "or MAXENT_JAX_NATIVE=0 turns the kernels off and silences this."
        )
        return None
    return dict(TARGETS)
