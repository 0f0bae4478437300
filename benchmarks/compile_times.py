"""Compile time of the core's reverse-mode programs, rematerialised vs stored.

``checkpoint_every="auto"`` stores every step of a small pass (T·S·A·K <= 2^20 elements) and
rematerialises a large one in segments of ⌈√T⌉ steps; this script times the XLA compilation of
``jax.grad`` and ``jax.hessian`` of ``log_likelihood`` on the quickstart's 25-state gridworld with
segments (``checkpoint_every=4``, what ⌈√T⌉ gives at T = 10) and stored (``None``, what "auto"
now picks there), each compiled ``--repeats`` times (fresh jit objects) and the median reported.
Then the run time of one gradient step at the storage budget's edge (a sparse S = 20000, A = 4,
K = 2, T = 6 MDP: T·S·A·K = 960k <= 2^20, so "auto" stores), stored vs segments of 3, median of
7 calls after compilation, wall and CPU time.

    python3 benchmarks/compile_times.py [--horizon 10] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

# benchmarks/batched.py's timer (a script's own folder is on sys.path)
from batched import median_times

import maxent_jax as mj
from maxent_jax.envs import gridworld


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    T = args.horizon
    mdp = gridworld(5, slip=0.1)
    r = jnp.zeros(mdp.num_states).at[-1].set(1.0)
    expert = mj.soft_value_iteration(mdp, r, horizon=T)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, expert.policy, num_trajectories=200)
    every = mj.likelihood.segment_length(T, "auto")  # the segment length without the size rule
    print(f"gridworld 5x5, T = {T}, {jax.devices()[0].device_kind}; median of {args.repeats} compiles")
    for name, transform in (("grad", jax.grad), ("hessian", jax.hessian)):
        row = []
        for ce in (every, None):
            times = []
            for _ in range(args.repeats):
                f = jax.jit(
                    transform(lambda r, ce=ce: mj.log_likelihood(mdp, r, demos, horizon=T, checkpoint_every=ce))
                )
                lowered = f.lower(r)
                t = time.perf_counter()
                lowered.compile()
                times.append(time.perf_counter() - t)
            row.append(statistics.median(times))
        print(f"{name:8s} segments of {every}: {row[0]:.2f} s   stored: {row[1]:.2f} s   ratio {row[0] / row[1]:.2f}x")
    edge_of_the_budget()


def edge_of_the_budget():
    rng = np.random.default_rng(0)
    S, A, K, T = 20000, 4, 2, 6
    mdp = mj.SparseMDP(
        rng.integers(S, size=(S, A, K)),
        rng.dirichlet(np.ones(K), size=(S, A)),
        np.full(S, 1 / S),
        features=rng.normal(size=(S, 3)).astype(np.float32),
    )
    r = jnp.asarray(mdp.features @ np.array([1.0, -0.5, 0.2], np.float32))
    demos = mj.sample_demonstrations(
        jax.random.PRNGKey(0), mdp, mj.soft_value_iteration(mdp, r, horizon=T).policy, num_trajectories=64
    )
    picked = mj.likelihood.segment_length(T, "auto", mdp)
    row = []
    for ce in (None, 3):
        g = jax.jit(jax.grad(lambda r, ce=ce: mj.log_likelihood(mdp, r, demos, horizon=T, checkpoint_every=ce)))
        row.append(median_times(g, (r,), 7))  # (wall, CPU) medians after a warm-up call
    print(
        f"gradient step, sparse S = {S}, A = {A}, K = {K}, T = {T} (T·S·A·K = {T * S * A * K}; "
        f"auto picks {'stored' if picked is None else picked}), wall / CPU: stored "
        f"{1e3 * row[0][0]:.1f} / {1e3 * row[0][1]:.1f} ms, segments of 3 "
        f"{1e3 * row[1][0]:.1f} / {1e3 * row[1][1]:.1f} ms"
    )


if __name__ == "__main__":
    main()
