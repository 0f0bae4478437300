"""Core engine benchmark: backward + forward pass and the log-likelihood gradient.

    python3 benchmarks/core.py               # dense S = 1024 and sparse S = 100,000; A = 4, T = 100
    python3 benchmarks/core.py --dtype float64
    python3 benchmarks/core.py --reps 10 --sparse-states 20000

For each MDP: `pass` = soft_value_iteration (causal, boundary "fixed") + state_visitation;
`grad` = jax.grad of log_likelihood (32 demonstrations) w.r.t. the state reward. Compile time is
reported apart (lower + compile of a fresh jit); times are the median of --reps calls after one
warm-up call, each blocked until ready. The visitation of the sparse MDP is checked against a
NumPy reference of the same recurrences before anything is timed.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np

import _peer_common as pc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--actions", type=int, default=4)
    ap.add_argument("--dense-states", type=int, default=1024)
    ap.add_argument("--sparse-states", type=int, default=100_000)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    for name in ("horizon", "actions", "dense_states", "sparse_states", "reps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")

    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import maxent_jax as mx

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    T = args.horizon
    pass_fn, grad_fn = pc.jax_functions(T)
    print(
        f"# maxent_jax core benchmark: device {jax.devices()[0].device_kind} ({jax.devices()[0]}), "
        f"{args.dtype}, T = {T}, A = {args.actions}, {pc.load_note()}",
        flush=True,
    )
    rows = []
    for label, m in (
        ("dense", pc.dense_random(args.dense_states, args.actions, seed=0)),
        ("sparse (B = 4)", pc.random_sparse(args.sparse_states, args.actions, 4, seed=0)),
    ):
        mdp = pc.jax_mdp(m, dtype)
        reward = jnp.asarray(m.reward, dtype)
        s, a = pc.sample_demos(m, T, 32, seed=1)
        demos = mx.Demonstrations(jnp.asarray(s), jnp.asarray(a))
        pass_c, pass_compile = pc.compile_fn(pass_fn, (mdp, reward))
        vis = np.asarray(pass_c(mdp, reward))
        if m.sparse:
            ref = pc.numpy_mce_sparse(m, T)[1]
            err = float(np.abs(vis - ref).max())
            tol = 1e-3 if args.dtype == "float32" else 1e-8
            if err > tol:
                raise SystemExit(f"{label}: visitation differs from the NumPy reference by {err:.3g} > {tol:g}")
            check = f"numpy {err:.1e}"
        else:
            err = float(np.abs(vis.sum(1) - 1).max())
            check = f"rows sum to 1 +- {err:.1e}"
        pass_s, pass_min, _ = pc.time_calls(pass_c, (mdp, reward), reps=args.reps)
        grad_c, grad_compile = pc.compile_fn(grad_fn, (mdp, reward, demos))
        grad_s, grad_min, g = pc.time_calls(grad_c, (mdp, reward, demos), reps=args.reps)
        if not np.all(np.isfinite(np.asarray(g))):
            raise SystemExit(f"{label}: gradient is not finite")
        rows.append(
            dict(
                mdp=label,
                S=f"{m.num_states:,}",
                A=m.num_actions,
                T=T,
                pc=f"{pass_compile:.2f} s",
                p=pc.fmt_time(pass_s),
                pmin=pc.fmt_time(pass_min),
                gc=f"{grad_compile:.2f} s",
                g=pc.fmt_time(grad_s),
                gmin=pc.fmt_time(grad_min),
                check=check,
            )
        )
        print("  ", rows[-1], flush=True)
        del mdp, pass_c, grad_c
    print()
    pc.print_table(
        rows,
        [
            ("mdp", "MDP"),
            ("S", "S"),
            ("A", "A"),
            ("T", "T"),
            ("pc", "pass compile"),
            ("p", "pass median"),
            ("pmin", "pass min"),
            ("gc", "grad compile"),
            ("g", "grad median"),
            ("gmin", "grad min"),
            ("check", "check"),
        ],
    )
    print(f"peak RSS {pc.fmt_bytes(pc.maxrss_bytes())}; {pc.load_note()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
