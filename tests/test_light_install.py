"""The core install (``pip install -e .``: jax, optax, chex, numpy, tqdm) imports and runs the main
job; the optional dependencies are extras, imported only where a function needs them.

The test runs a fresh interpreter in which the extras' top-level packages cannot be imported
(``sys.modules[name] = None`` makes ``import name`` raise ``ImportError``), as on a machine where
they are not installed.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

ROOT = pathlib.Path(__file__).resolve().parents[1]
# the optional dependencies' top-level packages (pyproject.toml's extras)
BLOCKED = ("gymnasium", "highway_env", "pygame", "matplotlib", "pyrosm", "sumolib", "pandas")

_SHIM = textwrap.dedent(f"""
    import sys
    for name in {BLOCKED!r}:
        sys.modules[name] = None
""")


def _run(code: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-c", _SHIM + textwrap.dedent(code)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_the_shim_blocks_an_import():
    """The blocking works: a module that imports matplotlib at the top fails to import."""
    proc = _run("import matplotlib.figure")
    assert proc.returncode != 0 and "No module named 'matplotlib.figure'" in proc.stderr, proc.stderr


def test_demo_runs_without_the_extras():
    proc = _run(
        """
        import runpy
        sys.argv = ["maxent_jax.demo", "--size", "5", "--steps", "30", "--horizon", "10"]
        runpy.run_module("maxent_jax.demo", run_name="__main__")
        blocked = [n for n in {blocked!r} if sys.modules.get(n, "absent") not in (None, "absent")]
        assert not blocked, blocked
    """.replace("{blocked!r}", repr(BLOCKED))
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "learned" in proc.stdout and "expected value difference" in proc.stdout, proc.stdout


def test_public_modules_import_without_the_extras():
    """Every public import path imports on the core install; a figure names the extra to install."""
    proc = _run("""
        import importlib
        for name in ["maxent_jax", "maxent_jax.batched", "maxent_jax.sweep", "maxent_jax.sharding",
                     "maxent_jax.checkpoint", "maxent_jax.plotting", "maxent_jax.routing",
                     "maxent_jax.routing.plot", "maxent_jax.envs", "maxent_jax.envs.gridworlds",
                     "maxent_jax.envs.objectworld", "maxent_jax.envs.binaryworld",
                     "maxent_jax.envs.intersection", "maxent_jax.envs.highway",
                     "maxent_jax.envs.toy_text", "maxent_jax.cli"]:
            importlib.import_module(name)
        from maxent_jax import plotting
        try:
            plotting.plot_reward_grid([0.0, 1.0, 2.0, 3.0], (2, 2))
        except ImportError as e:
            assert "maxent-jax[plot]" in str(e), e
        else:
            raise AssertionError("plot_reward_grid drew without matplotlib")
        from maxent_jax.envs import highway
        try:
            highway.ttc_grid(None)
        except ImportError as e:
            assert "maxent-jax[highway]" in str(e), e
        else:
            raise AssertionError("ttc_grid ran without highway-env")
    """)
    assert proc.returncode == 0, proc.stderr[-3000:]
