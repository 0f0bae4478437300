"""Benchmark: a 64-point hyperparameter sweep as ONE compiled vmap vs 64 separate ``fit`` calls.

    python3 benchmarks/sweep.py [--size 8] [--steps 100] [--horizon 20] [--demos 100]

Grid: 4 learning rates x 4 L2 weights x 2 temperatures x 2 seeds = 64 fits on the grid-world demo
(``maxent_jax.demo``: hidden linear reward over 4 features, soft-optimal demonstrations).

* ``sweep``: ``maxent_jax.sweep.sweep`` -- one vmapped program over the 64 points.
* ``separate``: a Python loop of 64 ``maxent_jax.fit`` calls. ``learning_rate`` and ``l2`` are
  array leaves of ``fit`` and one reward-model object is reused per temperature, so the loop
  compiles twice (once per temperature) and then only dispatches: the fairest loop we can write.

Each is timed twice: the first call includes compilation, the second (same shapes, cached
executables) is the steady-state cost; ``block_until_ready`` closes every timing. The script also
checks that the two give the same parameters. Progress bars are on (``--no-progress`` hides them).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp
import numpy as np

import maxent_jax as mj
from maxent_jax.demo import default_features
from maxent_jax.envs.gridworld import gridworld
from maxent_jax.sweep import sweep

LRS = (0.02, 0.05, 0.1, 0.2)
L2S = (0.0, 0.001, 0.01, 0.1)
TEMPS = (1.0, 2.0)
SEEDS = (0, 1)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=8, help="grid side (S = size^2)")
    p.add_argument("--steps", type=int, default=100, help="Adam steps per fit")
    p.add_argument("--horizon", type=int, default=20, help="T")
    p.add_argument("--demos", type=int, default=100, help="demonstrations")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = p.parse_args(argv)
    progress = not args.no_progress

    mdp = gridworld(args.size, slip=0.1, features=default_features(args.size))
    r_true = mdp.features @ jnp.asarray([2.0, -1.5, 0.5, 0.3], mdp.features.dtype)
    expert = mj.soft_value_iteration(mdp, r_true, horizon=args.horizon)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, expert.policy, num_trajectories=args.demos)
    grid = list(itertools.product(LRS, L2S, TEMPS, SEEDS))
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform} ({platform.processor() or '?'}, "
        f"{os.cpu_count()} CPUs); grid world {args.size}x{args.size} (S = {mdp.num_states}, "
        f"A = {mdp.num_actions}), T = {args.horizon}, {args.demos} demonstrations, "
        f"{args.steps} steps per fit, {len(grid)} grid points"
    )

    def run_sweep():
        res = sweep(
            mdp,
            demos,
            horizon=args.horizon,
            learning_rate=LRS,
            l2=L2S,
            temperature=TEMPS,
            seeds=SEEDS,
            steps=args.steps,
            progress=progress,
        )
        jax.block_until_ready(res.params)
        return res

    base = mj.linear_reward()
    models = {t: mj.RewardModel(base.init, lambda p, f, t=t: base.apply(p, f) / t) for t in TEMPS}

    def run_separate():
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(grid), desc="64 separate fits", unit="fit")
        out = []
        for lr, l2, temp, seed in grid:
            r = mj.fit(
                mdp,
                demos,
                horizon=args.horizon,
                reward_model=models[temp],
                learning_rate=lr,
                l2=l2,
                key=jax.random.PRNGKey(seed),
                steps=args.steps,
            )
            out.append(r.params)
            if bar is not None:
                bar.update(1)
        jax.block_until_ready(out)
        if bar is not None:
            bar.close()
        return out

    times = {}
    for name, fn in (("sweep", run_sweep), ("separate", run_separate)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        t1, c1 = time.perf_counter(), time.process_time()
        second = fn()
        t2, c2 = time.perf_counter(), time.process_time()
        times[name] = (t1 - t0, t2 - t1, second, c1 - c0, c2 - c1)

    sweep_params = np.asarray(times["sweep"][2].params)
    separate_params = np.stack([np.asarray(x) for x in times["separate"][2]])
    err = float(np.max(np.abs(sweep_params - separate_params)))

    print()
    print("wall = elapsed seconds; cpu = CPU seconds of this process, all threads (robust to other")
    print("load on a shared machine)")
    print(f"{'':>28} {'first call':>21} {'steady state':>21} {'per fit, steady':>16}")
    print(f"{'':>28} {'wall (s)':>10} {'cpu (s)':>10} {'wall (s)':>10} {'cpu (s)':>10} {'cpu (ms)':>16}")
    for name, label in (("sweep", "sweep: one compiled vmap"), ("separate", "64 separate fit calls")):
        a, b, _, ca, cb = times[name]
        print(f"{label:>28} {a:10.2f} {ca:10.2f} {b:10.2f} {cb:10.2f} {1000 * cb / len(grid):16.1f}")
    sw, se = times["sweep"], times["separate"]
    print(
        f"sweep vs separate, first call: {se[0] / sw[0]:.1f}x less wall time, "
        f"{se[3] / sw[3]:.1f}x less CPU time; steady state: {se[1] / sw[1]:.1f}x less wall, "
        f"{se[4] / sw[4]:.1f}x less CPU"
    )
    print(f"max |params(sweep) - params(separate)| = {err:.2e}")
    return times


if __name__ == "__main__":
    main()
