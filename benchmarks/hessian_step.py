"""Benchmark: one backup step of the second order, batched against a loop, to see where
``jax.vmap(jax.hessian(log_likelihood))`` loses to a loop of single Hessians (benchmarks/batched.py).

    python3 benchmarks/hessian_step.py [--states 4096] [--batch 16] [--columns 4] [--reps 7]

One sparse backup (S states, A = 4 actions, B = 4 successors, float32) and N batch elements
(values, rewards and cotangents per element, the MDP shared). Each row times a loop of N single
jitted calls against one ``jax.jit(jax.vmap(...))`` call (median wall time after a warm-up):

* ``vjp``: the reverse step (``backup_vjp``, the native kernel);
* ``vjp jvp``: its JVP in (cotangent, V_{t+1}, reward), the primal on the kernel and the tangent
  from ``_vjp_tangent`` (jnp and the push kernel): what forward-over-reverse runs per step;
* ``value jvp``: the backup's JVP (``backup_value`` and ``backup_jvp``);
* ``... x K``: the same with K tangent columns per element (``jax.vmap`` over the tangents, as
  ``jax.hessian``'s ``jacfwd`` has them) inside the batch.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
import jax.numpy as jnp
import numpy as np
from batched import median_times

from maxent_jax import _backup

A, B = 4, 4


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--states", type=int, default=4096)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--columns", type=int, default=4)
    p.add_argument("--reps", type=int, default=7)
    args = p.parse_args(argv)
    S, N, K = args.states, args.batch, args.columns
    rng = np.random.default_rng(0)
    f32 = jnp.float32
    succ = jnp.asarray(rng.integers(S, size=(B, A, S)), jnp.int32)
    prob = jnp.asarray(rng.dirichlet(np.ones(B), size=(A, S)).transpose(2, 0, 1), f32)
    pmask, terminal, discount = jnp.ones((A, S), bool), jnp.zeros(S, bool), jnp.ones(1, f32)
    v_terminal = jnp.zeros(S, f32)
    normal = lambda *shape: jnp.asarray(rng.normal(size=shape), f32)  # noqa: E731
    v, r, ct = normal(N, S), normal(N, A, S), normal(N, S)
    dct, dv, dr = normal(N, K, S), normal(N, K, S), normal(N, K, A, S)
    mdp = (discount, succ, prob, pmask, terminal)

    def vjp(ct, v, r):
        return _backup._vjp_p.bind(ct, v, r, *mdp, causal=True, batch=())

    def vjp_jvp(ct, v, r, dct, dv, dr):
        return jax.jvp(vjp, (ct, v, r), (dct, dv, dr))

    def value_jvp(v, r, dv, dr):
        step = lambda v, r: _backup._value_p.bind(  # noqa: E731
            v, r, discount, v_terminal, succ, prob, pmask, terminal, causal=True, batch=()
        )
        return jax.jvp(step, (v, r), (dv, dr))

    def columns(f, n_primals):
        # K tangent columns per element, as jacfwd makes them (the primal outputs shared)
        def g(*a):
            return jax.vmap(lambda *t: f(*a[:n_primals], *t), out_axes=(None, 0))(*a[n_primals:])

        return g

    rows = [
        ("vjp", vjp, (ct, v, r)),
        ("vjp jvp", vjp_jvp, (ct, v, r, dct[:, 0], dv[:, 0], dr[:, 0])),
        ("value jvp", value_jvp, (v, r, dv[:, 0], dr[:, 0])),
        (f"vjp jvp x {K}", columns(vjp_jvp, 3), (ct, v, r, dct, dv, dr)),
        (f"value jvp x {K}", columns(value_jvp, 2), (v, r, dv, dr)),
    ]
    print(f"S = {S}, A = {A}, B = {B}, float32, N = {N} batch elements; jax {jax.__version__}")
    print("| step | loop of N jitted calls | jax.vmap | loop / vmap |")
    print("| --- | --- | --- | --- |")
    for name, fn, xs in rows:
        single, batched = jax.jit(fn), jax.jit(jax.vmap(fn))
        t_loop = median_times(lambda: [single(*[x[i] for x in xs]) for i in range(N)], (), args.reps)[0]
        t_vmap = median_times(batched, xs, args.reps)[0]
        print(f"| {name} | {t_loop * 1e3:.2f} ms | {t_vmap * 1e3:.2f} ms | {t_loop / t_vmap:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
