"""The main job on an embedded default: learn a gridworld reward from simulated demonstrations.

    python3 -m maxent_jax.demo [--size 8] [--slip 0.1] [--demos 200] [--horizon 20] ...

A hidden linear reward over four interpretable features generates soft-optimal demonstrations;
``fit`` recovers the weights by maximum causal entropy IRL and the script prints the true and the
recovered weights with their standard errors (``standard_errors``: the inverse observed
information of the demonstrations' log-likelihood), the log-likelihoods and the expected value
difference.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import maxent_jax as mj
from maxent_jax.cli import nonnegative_int, positive_float, positive_int, probability
from maxent_jax.envs.gridworlds import grid_coordinates, gridworld

__all__ = ["FEATURE_NAMES", "default_features", "main"]

FEATURE_NAMES = ("goal", "puddle", "row / size", "col / size")


def default_features(size: int) -> np.ndarray:
    """``[S, 4]``: goal cell (bottom right), puddle cells (a band across the middle), coordinates."""
    rc = grid_coordinates(size)
    goal = (rc[:, 0] == size - 1) & (rc[:, 1] == size - 1)
    puddle = (rc[:, 0] == size // 2) & (rc[:, 1] >= 1) & (rc[:, 1] < size - 1)
    return np.stack([goal, puddle, rc[:, 0] / size, rc[:, 1] / size], axis=-1).astype(np.float64)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        prog="maxent-jax gridworld",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--size", type=positive_int, default=8, help="grid side length (S = size²), >= 2")
    parser.add_argument("--slip", type=probability, default=0.1, help="probability of moving in another direction")
    parser.add_argument("--demos", type=positive_int, default=200, help="number of demonstrations")
    parser.add_argument("--horizon", type=positive_int, default=20, help="decisions per demonstration (T)")
    parser.add_argument("--steps", type=positive_int, default=300, help="optimisation steps")
    parser.add_argument("--lr", type=positive_float, default=0.1, help="Adam learning rate")
    parser.add_argument("--method", choices=["causal", "ziebart2008"], default="causal", help="MaxEnt variant")
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="PRNG seed for the demonstrations")
    parser.add_argument(
        "--weights",
        type=float,
        nargs=4,
        default=(2.0, -1.5, 0.5, 0.3),
        metavar=("GOAL", "PUDDLE", "ROW", "COL"),
        help="the hidden true reward weights",
    )
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    args = parser.parse_args(argv)
    if args.size < 2:  # a 1x1 grid has no move to learn from
        parser.error(f"argument --size: must be >= 2, got {args.size}")

    mdp = gridworld(args.size, slip=args.slip, features=default_features(args.size))
    theta_true = jnp.asarray(args.weights, mdp.features.dtype)
    r_true = mdp.features @ theta_true
    opts = dict(horizon=args.horizon, method=args.method)
    expert = mj.soft_value_iteration(mdp, r_true, **opts)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(args.seed), mdp, expert.policy, num_trajectories=args.demos)
    t0 = time.perf_counter()
    result = mj.fit(mdp, demos, steps=args.steps, learning_rate=args.lr, progress=args.progress, **opts)
    jax.block_until_ready(result.params)
    seconds = time.perf_counter() - t0
    ll_true = float(mj.log_likelihood(mdp, r_true, demos, **opts))
    ll_fit = float(mj.log_likelihood(mdp, result.reward, demos, **opts))
    evd = float(mj.expected_value_difference(mdp, r_true, result.reward, horizon=args.horizon))
    try:  # the inverse observed information of the 200 trajectories' total log-likelihood
        se = np.asarray(mj.standard_errors(mdp, demos, result.params, **opts))
        se_note = ""
    except ValueError as err:  # ziebart2008 on slippery grids is not concave; singular designs
        se, se_note = np.full(len(FEATURE_NAMES), np.nan), f"(no standard errors: {err})"
    print(
        f"gridworld {args.size}x{args.size}, slip {args.slip}, {args.demos} demonstrations, "
        f"T = {args.horizon}, method {args.method}; fit: {args.steps} Adam steps in {seconds:.2f} s (compilation included)"
    )
    print(f"{'feature':>12} {'true':>8} {'learned':>8} {'s.e.':>7}")
    for name, t, w, e in zip(FEATURE_NAMES, np.asarray(theta_true), np.asarray(result.params), se):
        print(f"{name:>12} {t:8.3f} {w:8.3f} {e:7.3f}")
    if se_note:
        print(se_note)
    print(f"mean log-likelihood of the demonstrations: true reward {ll_true:.4f}, learned {ll_fit:.4f}")
    print(f"expected value difference (true reward, hard-optimal policies): {evd:.4f}")
    print(f"final feature-expectation gap: {float(result.history.feature_gap[-1]):.4f}")
    return dict(
        theta_true=np.asarray(theta_true),
        theta=np.asarray(result.params),
        se=se,
        ll_true=ll_true,
        ll_fit=ll_fit,
        evd=evd,
    )


if __name__ == "__main__":
    main()
