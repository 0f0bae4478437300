"""The linter's rules (pyproject.toml, [tool.ruff.lint]) hold over the package, its tests and its
benchmarks: pyflakes (unused or undefined names, imports), pycodestyle's error-level checks and no
unused noqa comment; and the code is as ``ruff format`` writes it (one line width, 120)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_check_is_clean():
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--no-cache", "maxent_jax", "tests", "benchmarks"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, f"ruff check found problems:\n{proc.stdout}{proc.stderr}"


def test_ruff_format_is_clean():
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", "format", "--check", "--no-cache", "maxent_jax", "tests", "benchmarks"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, f"ruff format would change files (run `ruff format`):\n{proc.stdout}{proc.stderr}"
