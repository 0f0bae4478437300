"""Benchmark: ``fit`` with an optimizer object built anew for every call (as written inline).

    python3 benchmarks/fit_recompile.py [--size 6] [--steps 50] [--calls 50]

Problem: the grid world of ``maxent-jax gridworld`` (``--size`` x ``--size``, T = 15, 100
demonstrations). For ``optax.lbfgs()`` and ``optax.adam(1e-2)`` the script times ``fit``'s first
call (compilation included), a second call with the same optimizer object, and a second call with
a new but equal object (``optax.lbfgs()`` written again), then runs ``--calls`` more calls with a
new object each and prints the process's resident memory (RSS, from /proc/self/statm) before and
after them, with the number of XLA compilations they triggered (``jax.monitoring``'s
``backend_compile_duration`` events). ``block_until_ready`` closes every timing; wall and CPU
seconds (``time.process_time``, all threads) are printed, CPU being the robust figure on a shared
machine. The parameters of the equal-object calls are checked against the first call's.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
import jax.numpy as jnp
import numpy as np
import optax

import maxent_jax as mj
from _peer_common import timed_call as _timed
from maxent_jax.cli import positive_int

COMPILES = [0]


def _count(name, secs, **kwargs):
    if name == "/jax/core/compile/backend_compile_duration":
        COMPILES[0] += 1


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--size", type=positive_int, default=6, help="grid side length")
    p.add_argument("--steps", type=positive_int, default=50, help="optimisation steps per fit")
    p.add_argument(
        "--calls", type=positive_int, default=50, help="calls with a new equal optimizer each, for the memory column"
    )
    args = p.parse_args(argv)

    from maxent_jax.demo import default_features
    from maxent_jax.envs.gridworld import gridworld

    jax.monitoring.register_event_duration_secs_listener(_count)
    T = 15
    mdp = gridworld(args.size, slip=0.1, features=default_features(args.size))
    theta = jnp.asarray([2.0, -1.5, 0.5, 0.3], mdp.features.dtype)
    expert = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, expert.policy, num_trajectories=100)

    def fit(opt):
        return mj.fit(mdp, demos, horizon=T, steps=args.steps, optimizer=opt).params

    print(
        f"fit: {args.size}x{args.size} grid world, T = {T}, {args.steps} steps, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}"
    )
    print(
        "| optimizer | first call, wall / CPU (s) | same object again | equal new object "
        f"| RSS before / after {args.calls} more new objects (MB) | compilations in them |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for name, make in (("optax.lbfgs()", lambda: optax.lbfgs()), ("optax.adam(1e-2)", lambda: optax.adam(1e-2))):
        opt = make()
        first, w1, c1 = _timed(lambda opt=opt: fit(opt))
        _, w2, c2 = _timed(lambda opt=opt: fit(opt))
        again, w3, c3 = _timed(lambda: fit(make()))
        np.testing.assert_array_equal(np.asarray(first), np.asarray(again))
        before, n0 = _rss_mb(), COMPILES[0]
        for _ in range(args.calls):
            jax.block_until_ready(fit(make()))
        after = _rss_mb()
        print(
            f"| `{name}` | {w1:.2f} / {c1:.2f} | {w2:.3f} / {c2:.3f} | {w3:.3f} / {c3:.3f} "
            f"| {before:.0f} / {after:.0f} | {COMPILES[0] - n0} |"
        )


if __name__ == "__main__":
    main()
