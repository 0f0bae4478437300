"""The linter's rules (pyproject.toml, [tool.ruff.lint]) hold over the package, its tests and its
benchmarks: pyflakes (unused or undefined names, imports), pycodestyle's error-level checks and no
unused noqa comment; and the code is as ``ruff format`` writes it (one line width, 120)."""

from __future__ import annotations

import re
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


# Development history (optimisation rounds, issue numbers) belongs in benchmarks/HISTORY.md; the
# package, its tests and its user docs state reasons, not the order they were found in.
_HISTORY = re.compile(r"\brounds? \d|\bissues? #?\d+|\bround-\d")


def _history_mentions(paths):
    found = []
    for path in paths:
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if _HISTORY.search(line):
                found.append(f"{path}:{i}: {line.strip()}")
    return found


def test_no_development_history_outside_history_md():
    paths = [
        *sorted((ROOT / "maxent_jax").rglob("*.py")),
        *sorted((ROOT / "maxent_jax").rglob("*.cc")),
        *sorted((ROOT / "tests").glob("*.py")),
        *sorted((ROOT / "docs").rglob("*.md")),
        ROOT / "README.md",
    ]
    paths = [p for p in paths if p.name != "test_lint.py"]  # this file names the pattern
    found = _history_mentions(paths)
    assert not found, "development history outside benchmarks/HISTORY.md:\n" + "\n".join(found)


def test_the_history_check_can_fail(tmp_path):
    bad = tmp_path / "module.py"
    bad.write_text("x = 1  # faster since round 5\n# see issue 19\ny = round(x, 2)  # not history\n")
    assert len(_history_mentions([bad])) == 2
