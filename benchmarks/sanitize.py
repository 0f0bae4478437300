"""The native kernels' tests against a build with AddressSanitizer and UndefinedBehaviorSanitizer.

    python3 benchmarks/sanitize.py                 # tests/test_backup.py, test_push.py, test_kernel_*.py
    python3 benchmarks/sanitize.py -k "not slow"   # extra arguments go to pytest

Builds ``maxent_jax/_kernels/soft_backup.cc`` with ``-fsanitize=address,undefined
-fno-omit-frame-pointer -O1 -g`` (through ``MAXENT_JAX_CXXFLAGS``, which also enters the cache
key) into a temporary cache, then runs the tests in one pytest process with the ASan runtime
preloaded (Python itself is not instrumented, so the runtime must come first: ``LD_PRELOAD`` of
``$(c++ -print-file-name=libasan.so)``, and of libstdc++ after it). Leak detection is off (CPython frees little at exit by
design); ``MAXENT_JAX_THREADS`` is unset, so the kernels run on XLA's threads as they do by
default. The sanitizers write their reports to files (pytest captures the processes' stderr),
which the summary at the end counts and quotes; exit status 0 only when the tests pass and no
report was written.
"""

from __future__ import annotations

import glob
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SANITIZE_FLAGS = "-fsanitize=address,undefined -fno-omit-frame-pointer -O1 -g"


def _library_path(cxx: list, name: str) -> str:
    p = subprocess.run([*cxx, f"-print-file-name={name}"], capture_output=True, text=True, check=False)
    path = p.stdout.strip()
    if p.returncode != 0 or not os.path.isabs(path) or not os.path.exists(path):
        sys.exit(
            f"sanitize.py: {shlex.join(cxx)} has no {name} (-print-file-name={name} gave {path!r}); "
            "install the compiler's runtime libraries (Debian: libgcc-12-dev)"
        )
    return path


def _preload(cxx: list) -> list:
    """The ASan runtime, then libstdc++: python is not linked to libstdc++, so without it ASan
    starts before the C++ runtime exists and aborts at jaxlib's first C++ exception
    ("CHECK failed: ... real___cxa_throw")."""
    return [_library_path(cxx, "libasan.so"), _library_path(cxx, "libstdc++.so")]


def _reports(logs: Path) -> list:
    found = []
    for f in sorted(logs.iterdir()):
        text = f.read_text(errors="replace")
        if text.strip():
            found.append((f, text))
    return found


def main(argv: list) -> int:
    cxx = shlex.split(os.environ.get("CXX") or "c++")
    if shutil.which(cxx[0]) is None:
        sys.exit(f"sanitize.py: no compiler {cxx[0]!r} (set CXX)")
    preload = _preload(cxx)
    work = Path(tempfile.mkdtemp(prefix="maxent_jax_sanitize_"))
    logs = work / "reports"
    logs.mkdir()
    env = dict(os.environ)
    env.pop("MAXENT_JAX_THREADS", None)
    env.update(
        MAXENT_JAX_NATIVE="1",
        MAXENT_JAX_CACHE=str(work / "cache"),
        MAXENT_JAX_CXXFLAGS=SANITIZE_FLAGS,
        LD_PRELOAD=" ".join([*preload, *([os.environ["LD_PRELOAD"]] if os.environ.get("LD_PRELOAD") else [])]),
        ASAN_OPTIONS=f"detect_leaks=0:log_path={logs}/asan",
        UBSAN_OPTIONS=f"print_stacktrace=1:log_path={logs}/ubsan",
        PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
    )
    print(f"sanitize.py: building with {shlex.join(cxx)} {SANITIZE_FLAGS} into {work / 'cache'}", flush=True)
    build = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from maxent_jax import _kernels; sys.exit(0 if _kernels.targets() is not None else 1)",
        ],
        env=env,
        cwd=ROOT,
        check=False,
    )
    libraries = sorted((work / "cache").glob("soft_backup-*.so"))
    if build.returncode != 0 or not libraries:
        print(f"sanitize.py: the sanitized build failed (see the warning above; reports in {logs})")
        for f, text in _reports(logs):
            print(f"--- {f.name}\n{text[:4000]}")
        return 1
    linked = subprocess.run(["ldd", str(libraries[0])], capture_output=True, text=True, check=False).stdout
    if "libasan" not in linked:
        print(f"sanitize.py: {libraries[0]} is not linked to libasan: the flags did not reach the build")
        return 1
    tests = [
        "tests/test_backup.py",
        "tests/test_push.py",
        *sorted(os.path.relpath(p, ROOT) for p in glob.glob(str(ROOT / "tests" / "test_kernel_*.py"))),
    ]
    command = [sys.executable, "-m", "pytest", "-p", "no:xdist", "-o", "addopts=-ra", "-q", *tests, *argv]
    print(f"sanitize.py: {shlex.join(command)}", flush=True)
    run = subprocess.run(command, env=env, cwd=ROOT, check=False)
    reports = _reports(logs)
    print("\n=== sanitize.py summary")
    print(f"library: {libraries[0]} ({SANITIZE_FLAGS})")
    print(f"pytest exit status: {run.returncode}" + (" (killed by a signal)" if run.returncode < 0 else ""))
    if not reports:
        print(f"sanitizer reports: none (clean); log path {logs}")
    for f, text in reports:
        kinds = sorted(
            {
                line.split("ERROR: ", 1)[-1].split(" on ")[0].strip()
                for line in text.splitlines()
                if "ERROR: AddressSanitizer" in line
            }
            | {line.strip() for line in text.splitlines() if "runtime error:" in line}
        )
        print(f"--- {f} ({len(text.splitlines())} lines)")
        for k in kinds[:10]:
            print(f"    {k}")
        print("    " + "\n    ".join(text.splitlines()[:30]))
    return 0 if run.returncode == 0 and not reports else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
