"""``maxent-jax sweep``: a hyperparameter sweep on the grid-world demo, as one compiled vmap.

    maxent-jax sweep [--size 6] [--learning-rates 0.02 0.05 0.1 0.2] [--l2 0 0.01] ...

A hidden linear reward (the one of ``maxent-jax gridworld``) generates soft-optimal
demonstrations; every combination of learning rate x L2 x temperature x seed is fitted at once by
``maxent_jax.sweep.sweep``. The script prints the tidy table, the best point by held-out
log-likelihood, and writes a plot (and optionally the table as CSV / the fits as a checkpoint).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax.cli import nonnegative_float, nonnegative_int, positive_float, positive_int, probability


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="maxent-jax sweep",
        description="Fit a grid of learning rates x L2 weights x temperatures x seeds on the "
        "grid-world demo as ONE compiled vmap, print the results table and plot it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--size", type=positive_int, default=6, help="grid side length (S = size^2), >= 2")
    p.add_argument("--slip", type=probability, default=0.1, help="probability that a move goes in another direction")
    p.add_argument("--horizon", type=positive_int, default=15, help="decisions per demonstration (T)")
    p.add_argument(
        "--demos", type=positive_int, default=100, help="training demonstrations (as many again are held out)"
    )
    p.add_argument(
        "--method",
        choices=["causal", "ziebart2008"],
        default="causal",
        help="MaxEnt variant (Ziebart 2010 causal, or Ziebart 2008)",
    )
    p.add_argument(
        "--learning-rates",
        type=positive_float,
        nargs="+",
        default=[0.02, 0.05, 0.1, 0.2],
        metavar="LR",
        help="Adam learning rates to sweep",
    )
    p.add_argument(
        "--l2",
        type=nonnegative_float,
        nargs="+",
        default=[0.0, 0.01],
        metavar="L2",
        help="L2 weights (l2 / 2 |theta|^2) to sweep",
    )
    p.add_argument(
        "--temperatures",
        type=positive_float,
        nargs="+",
        default=[1.0],
        metavar="TAU",
        help="demonstrator temperatures to sweep (reward / tau)",
    )
    p.add_argument(
        "--seeds",
        type=nonnegative_int,
        nargs="+",
        default=[0],
        metavar="SEED",
        help="reward-initialisation seeds to sweep",
    )
    p.add_argument("--steps", type=positive_int, default=100, help="optimisation steps of every fit")
    p.add_argument("--data-seed", type=nonnegative_int, default=0, help="PRNG seed of the simulated demonstrations")
    p.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("sweep.png"),
        help="where to write the plot (PNG/PDF/SVG by suffix)",
    )
    p.add_argument("--csv", type=pathlib.Path, default=None, help="also write the table as CSV")
    p.add_argument(
        "--checkpoint",
        type=pathlib.Path,
        default=None,
        help="also save the batched params / optimizer states / histories (.npz)",
    )
    p.add_argument(
        "--devices", type=positive_int, default=1, help="split the grid over this many devices (jax.sharding)"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv=None) -> dict:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.size < 2:
        parser.error(f"argument --size: must be >= 2, got {args.size}")
    import maxent_jax as mj
    from maxent_jax.demo import default_features
    from maxent_jax.envs.gridworld import gridworld
    from maxent_jax.plotting import plot_sweep, plot_training_curves, save_figure
    from maxent_jax.sweep import sweep

    mdp = gridworld(args.size, slip=args.slip, features=default_features(args.size))
    theta = jnp.asarray([2.0, -1.5, 0.5, 0.3], mdp.features.dtype)
    r_true = mdp.features @ theta
    expert = mj.soft_value_iteration(mdp, r_true, horizon=args.horizon, method=args.method)
    k_train, k_eval = jax.random.split(jax.random.PRNGKey(args.data_seed))
    demos = mj.sample_demonstrations(k_train, mdp, expert.policy, num_trajectories=args.demos)
    held_out = mj.sample_demonstrations(k_eval, mdp, expert.policy, num_trajectories=args.demos)

    mesh = None
    if args.devices > 1:
        from maxent_jax.sharding import batch_mesh

        if args.devices > jax.device_count():
            raise SystemExit(
                f"maxent-jax sweep: --devices {args.devices} but only {jax.device_count()} devices are visible"
            )
        mesh = batch_mesh(jax.devices()[: args.devices])
    t0 = time.perf_counter()
    result = sweep(
        mdp,
        demos,
        horizon=args.horizon,
        method=args.method,
        learning_rate=args.learning_rates,
        l2=args.l2,
        temperature=args.temperatures,
        seeds=args.seeds,
        steps=args.steps,
        true_reward=r_true,
        eval_demos=held_out,
        mesh=mesh,
        progress=not args.no_progress,
    )
    jax.block_until_ready(result.params)
    seconds = time.perf_counter() - t0
    rows = result.rows
    cols = ["learning_rate", "l2", "temperature", "seed", "final_loss", "final_grad_norm", "eval_log_likelihood", "evd"]
    print(
        f"sweep: {len(rows)} fits of {args.steps} steps on a {args.size}x{args.size} grid world "
        f"({args.demos} demonstrations, T = {args.horizon}, {args.method}) in {seconds:.2f} s "
        f"(compile included)"
    )
    print(" ".join(f"{c:>19}" for c in cols))
    for row in rows:
        print(" ".join(f"{row[c]:>19.6g}" for c in cols))
    best = result.best("eval_log_likelihood", mode="max")
    print(
        "best by held-out log-likelihood: "
        + ", ".join(
            f"{c}={best[c]:g}" for c in ("learning_rate", "l2", "temperature", "seed", "eval_log_likelihood", "evd")
        )
    )

    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 3.4), layout="constrained")
    ax0, ax1, ax2, ax3 = fig.subplots(1, 4)
    hue = "l2" if len(args.l2) > 1 else ("temperature" if len(args.temperatures) > 1 else None)
    plot_sweep(rows, x="learning_rate", y="eval_log_likelihood", hue=hue, ax=ax0, title="held-out log-likelihood")
    plot_sweep(rows, x="learning_rate", y="evd", hue=hue, ax=ax1, title="expected value difference")
    plot_training_curves(result.history, axes=[ax2, ax3], fields=("loss", "grad_norm"))
    save_figure(fig, args.out)
    print(f"plot written to {args.out}")
    if args.csv is not None:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        print(f"table written to {args.csv}")
    if args.checkpoint is not None:
        from maxent_jax.checkpoint import save_checkpoint

        save_checkpoint(
            args.checkpoint,
            params=result.params,
            opt_state=result.opt_state,
            history=result.history,
            step=args.steps,
            metadata={k: np.asarray(v).tolist() for k, v in result.grid.items()},
        )
        print(f"checkpoint written to {args.checkpoint}")
    return {"rows": rows, "best": best, "seconds": seconds}


if __name__ == "__main__":
    main()
