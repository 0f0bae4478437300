"""The checks on 8 simulated CPU devices (tests/test_sharding.py, tests/test_sharding_placement.py)
run in one subprocess: ``XLA_FLAGS`` must name the device count before jax starts its CPU backend,
so each such check needs a fresh process, and one process for all of them starts python, imports
jax and builds the 8-device backend once. Each check's script runs in its own namespace, in the
order of their names (a script may set module state, e.g. test_sharding_placement's lowered
per-action threshold, for the ones after it); a failing script does not stop the next.

The tests that read these results share one pytest-xdist worker (``xdist_group("eight_devices")``),
so the subprocess runs once per test run.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS: dict[str, str] = {}  # name -> the script's source, registered when its module is imported
GROUP = "eight_devices"

_DRIVER = r"""
import contextlib, io, json, sys, traceback
scripts = json.load(open(sys.argv[1]))
results = {}
for name, source in scripts.items():
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            exec(compile(source, f"<{name}>", "exec"), {"__name__": "__main__"})
        results[name] = [True, out.getvalue()]
    except BaseException:
        results[name] = [False, out.getvalue() + traceback.format_exc()]
    json.dump(results, open(sys.argv[2], "w"))
print("DRIVER DONE")
"""


def register(name: str, script: str) -> None:
    SCRIPTS[name] = script


@functools.cache
def _run_all(names: tuple[str, ...]) -> tuple[dict, str]:
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("MAXENT_JAX_NATIVE", None)  # the kernels on, as a user has them
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = os.path.join(tmp, "scripts.json"), os.path.join(tmp, "results.json")
        with open(src, "w") as f:
            json.dump({n: SCRIPTS[n] for n in names}, f)
        proc = subprocess.run(
            [sys.executable, "-c", _DRIVER, src, dst], capture_output=True, text=True, env=env, cwd=REPO, timeout=900
        )
        results = json.load(open(dst)) if os.path.exists(dst) else {}
    return results, f"exit {proc.returncode}\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"


def run(name: str) -> str:
    """The stdout of the registered script ``name``, run with every other registered one in one
    8-device subprocess; fails the calling test with the script's traceback if it raised."""
    results, log = _run_all(tuple(sorted(SCRIPTS)))
    assert name in results, f"the 8-device subprocess did not run {name}: {log}"
    ok, out = results[name]
    assert ok, f"{name} failed on 8 devices:\n{out[-8000:]}"
    return out
