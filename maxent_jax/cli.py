"""The ``maxent-jax`` command line: one subcommand per experiment.

    maxent-jax --help                 list the subcommands
    maxent-jax gridworld [options]    learn a grid-world reward from simulated demonstrations
    maxent-jax routes [options]       route choice on a road graph
    maxent-jax intersection [options] the intersection-crossing experiment
    maxent-jax highway [options]      highway-env driving
    maxent-jax sweep [options]        a hyperparameter sweep as one compiled vmap
    maxent-jax SUBCOMMAND --help      every option of one subcommand

Each subcommand forwards the rest of the command line to the ``main(argv)`` of its module,
imported only when that subcommand runs (so ``--help`` stays fast and a module that cannot be
imported only breaks its own subcommand, with a clear message). Progress bars are on by default
in these commands (``--no-progress`` where the subcommand offers it).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from typing import Callable, Optional, Sequence

__all__ = [
    "SUBCOMMANDS",
    "check_range",
    "discount_factor",
    "main",
    "nonnegative_float",
    "nonnegative_int",
    "positive_float",
    "positive_int",
    "probability",
]

# --------------------------------------------------------------------------------------------
# Argument types shared by the subcommands' parsers. An ``argparse`` ``type=`` that raises
# ``ArgumentTypeError`` gives the usage line, "error: argument --size: ..." and exit status 2;
# a ValueError deep inside an experiment would give a traceback instead.


def _number(kind, text: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid {kind.__name__} value: {text!r}") from None


def positive_int(text: str) -> int:
    """``type=`` for counts that must be >= 1."""
    value = _number(int, text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """``type=`` for counts and seeds that must be >= 0."""
    value = _number(int, text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """``type=`` for finite reals > 0 (learning rates, temperatures, lengths)."""
    value = _number(float, text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    """``type=`` for finite reals >= 0 (penalties, noise levels)."""
    value = _number(float, text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def probability(text: str) -> float:
    """``type=`` for a probability in [0, 1]."""
    value = _number(float, text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def discount_factor(text: str) -> float:
    """``type=`` for a discount in (0, 1]."""
    value = _number(float, text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1], got {text}")
    return value


def check_range(parser: argparse.ArgumentParser, name: str, pair) -> None:
    """``parser.error`` (exit 2) unless the ``LO HI`` pair of option ``name`` has LO <= HI."""
    lo, hi = pair
    if lo > hi:
        parser.error(f"argument {name}: the range is reversed (LO {lo:g} > HI {hi:g})")


# name -> (module, help line)
SUBCOMMANDS = {
    "gridworld": ("maxent_jax.demo", "learn a grid-world reward from simulated demonstrations (the main demo)"),
    "routes": (
        "maxent_jax.experiments.routes",
        "route-choice IRL on a road graph (goal-conditioned MaxEnt on a sparse MDP)",
    ),
    "intersection": ("maxent_jax.experiments.intersection", "learn to cross an intersection from demonstrations"),
    "highway": ("maxent_jax.experiments.highway", "IRL on highway-env driving demonstrations"),
    "sweep": (
        "maxent_jax.experiments.sweep",
        "fit a grid of learning rates x L2 x temperatures x seeds as one compiled vmap",
    ),
}


# the optional dependency a subcommand may miss -> the extra of pyproject.toml that installs it
_EXTRAS = {
    "matplotlib": "plot",
    "gymnasium": "envs",
    "highway_env": "highway",
    "pygame": "highway",
    "pyrosm": "routing",
    "sumolib": "routing",
}


def _parser() -> argparse.ArgumentParser:
    try:
        from importlib.metadata import version

        ver = version("maxent-jax")
    except Exception:  # not installed as a distribution (e.g. run from a checkout)
        ver = "unknown"
    p = argparse.ArgumentParser(
        prog="maxent-jax",
        description="JAX Maximum Entropy / Maximum Causal Entropy IRL experiments. Each "
        "subcommand runs one experiment on embedded defaults; "
        "'maxent-jax SUBCOMMAND --help' lists its options.",
    )
    p.add_argument("--version", action="version", version=f"maxent-jax {ver}")
    sub = p.add_subparsers(dest="command", metavar="SUBCOMMAND", title="subcommands")
    for name, (module, help_line) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_line, description=f"{help_line} ({module}.main)", add_help=False)
        sp.add_argument(
            "args",
            nargs=argparse.REMAINDER,
            help=f"options forwarded to {module}.main (see 'maxent-jax {name} --help')",
        )
    return p


def _load(name: str) -> Callable[[Optional[Sequence[str]]], Optional[int]]:
    module, _ = SUBCOMMANDS[name]
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        missing = getattr(e, "name", None)
        if missing and (module == missing or module.startswith(missing + ".")):
            raise SystemExit(f"maxent-jax {name}: the module {module} is not available in this installation ({e}).")
        extra = _EXTRAS.get((missing or "").split(".")[0], "all")
        raise SystemExit(
            f"maxent-jax {name}: importing {module} failed: {e}. Install the "
            f'missing dependency: pip install "maxent-jax[{extra}]".'
        )
    fn = getattr(mod, "main", None)
    if not callable(fn):
        raise SystemExit(f"maxent-jax {name}: {module} has no main(argv) function")
    return fn


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``maxent-jax``; returns the process exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not argv:
        parser.print_help()
        return 2
    # Dispatch by hand once the subcommand is known, so that everything after it (including
    # --help) reaches the subcommand's own parser untouched.
    if argv[0] in SUBCOMMANDS:
        fn = _load(argv[0])
        rc = fn(argv[1:])
        return int(rc) if isinstance(rc, (int, bool)) else 0
    parser.parse_args(argv)  # handles --help / --version / unknown names (exit 2)
    parser.print_help()  # pragma: no cover - parse_args exits for anything but a subcommand
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
