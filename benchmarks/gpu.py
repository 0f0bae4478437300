"""The speed suite sized for a GPU: sparse MDPs up to S = 10^6, dense up to S = 8192, and vmap
over batches of thousands of MDPs. One command, prints the device name and one table.

    python3 benchmarks/gpu.py            # on a GPU (budget: under 5 minutes)
    python3 benchmarks/gpu.py --smoke    # tiny sizes, runs on CPU in well under a minute

Work per case as in benchmarks/peers.py: pass = soft_value_iteration + state_visitation,
grad = jax.grad of log_likelihood (32 demonstrations) w.r.t. the state reward; compile time apart,
median of --reps calls after a warm-up. Cases up to S = 10^5 (and the first MDP of each batch) are
checked against the NumPy reference of the recurrences before they are timed.

Then benchmarks/batched.py's GPU profile (``--no-batched`` skips it): ``jax.vmap`` against a loop
of single calls for a sweep over one sparse MDP (S up to 10^6, batches up to 4096) and for
stacked MDPs (S = 256, 1024 and 4096 of them), with the agreement of the two.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np

import _peer_common as pc


def cases(smoke: bool):
    if smoke:
        return [
            dict(kind="sparse", size=1000, horizon=20),
            dict(kind="dense", size=128, horizon=20),
            dict(kind="grid", size=16, horizon=20),
            dict(kind="sparse", size=64, horizon=20, batch=8),
        ]
    return [
        dict(kind="sparse", size=10_000, horizon=100),
        dict(kind="sparse", size=100_000, horizon=100),
        dict(kind="sparse", size=1_000_000, horizon=100),
        dict(kind="grid", size=256, horizon=200),
        dict(kind="dense", size=1024, horizon=100),
        dict(kind="dense", size=4096, horizon=100),
        dict(kind="dense", size=8192, horizon=50),
        dict(kind="sparse", size=256, horizon=50, batch=1024),
        dict(kind="sparse", size=256, horizon=50, batch=4096),
        dict(kind="dense", size=256, horizon=50, batch=1024),
    ]


def run_case(c, *, dtype_name, reps):
    import jax.numpy as jnp

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    T, n = c["horizon"], c.get("batch", 0)
    case = pc.jax_case(c["kind"], c["size"], horizon=T, dtype=dtype, batch=n)
    ms, pass_fn, grad_fn = case.mdps_np, case.pass_fn, case.grad_fn
    args_p = (case.mdp, case.reward)
    args_g = args_p + (case.demos,)
    del case
    pass_c, pass_compile = pc.compile_fn(pass_fn, args_p)
    vis = np.asarray(pass_c(*args_p))
    first = vis[0] if n else vis
    m0 = ms[0]
    if m0.num_states <= 100_000:
        ref = pc.numpy_mce(m0, T)[1]
        err = float(np.abs(first.astype(np.float64) - ref).max())
        tol = 1e-3 if dtype_name == "float32" else 1e-8
        if err > tol:
            raise SystemExit(f"{c}: visitation differs from the NumPy reference by {err:.3g} > {tol:g}")
        check = f"numpy {err:.1e}"
    else:
        err = float(np.abs(first.sum(-1) - 1).max())
        check = f"rows sum to 1 +- {err:.1e}"
    pass_s, _, _ = pc.time_calls(pass_c, args_p, reps=reps)
    del pass_c
    grad_c, grad_compile = pc.compile_fn(grad_fn, args_g)
    grad_s, _, g = pc.time_calls(grad_c, args_g, reps=reps)
    if not np.all(np.isfinite(np.asarray(g))):
        raise SystemExit(f"{c}: gradient is not finite")
    S = m0.num_states
    return dict(
        case=c["kind"],
        S=f"{S:,}",
        A=m0.num_actions,
        T=T,
        N=n or 1,
        dtype=dtype_name,
        pc=f"{pass_compile:.2f} s",
        p=pc.fmt_time(pass_s),
        gc=f"{grad_compile:.2f} s",
        g=pc.fmt_time(grad_s),
        per=pc.fmt_time(pass_s / max(n, 1)),
        check=check,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check that the suite runs)")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--no-batched", action="store_true", help="skip benchmarks/batched.py's GPU profile")
    args = ap.parse_args(argv)
    if args.reps < 1:
        raise ValueError(f"--reps must be >= 1, got {args.reps}")
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dev = jax.devices()[0]
    print(
        f"# maxent_jax GPU suite: device {dev.device_kind} ({dev.platform}, {jax.device_count()} device(s)), "
        f"jax {jax.__version__}, {args.dtype}{', smoke sizes' if args.smoke else ''}",
        flush=True,
    )
    t0 = time.perf_counter()
    rows = []
    for c in cases(args.smoke):
        rows.append(run_case(c, dtype_name=args.dtype, reps=args.reps))
        print("  ", rows[-1], flush=True)
    print()
    pc.print_table(
        rows,
        [
            ("case", "case"),
            ("S", "S"),
            ("A", "A"),
            ("T", "T"),
            ("N", "N (vmap)"),
            ("dtype", "dtype"),
            ("pc", "pass compile"),
            ("p", "pass"),
            ("per", "pass per MDP"),
            ("gc", "grad compile"),
            ("g", "grad"),
            ("check", "check"),
        ],
    )
    if not args.no_batched:
        import jax.numpy as jnp

        import batched

        dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
        print(
            f"\n# benchmarks/batched.py, profile {'gpu-smoke' if args.smoke else 'gpu'}: vmap vs a loop of single "
            f"calls (A = {batched.A}, B = {batched.B}, T = {batched.T})"
        )
        print(batched.HEADER)
        e_ns = batched.exp_ns(dtype)
        for case, S, M in batched.PROFILES["gpu-smoke" if args.smoke else "gpu"]:
            batched.run_case(case, S, M, dtype, e_ns * 1e-9, args.reps)
    print(f"device: {dev.device_kind}; total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
