"""MaxEnt IRL on highway-env: learn the weights of highway-env's reward from driving, then drive.

    python3 -m maxent_jax.experiments.highway --train-episodes 10 --eval-episodes 50

1. The expert drives the real simulator (``highway-fast-v0``, headless): before each decision it
   rebuilds the time-to-collision MDP of the live traffic (:mod:`maxent_jax.envs.highway`) and
   runs hard value iteration on highway-env's own reward (``features @ reward_weights(config)``).
2. Every decision becomes one MDP with a one-step demonstration (the state the ego vehicle was in
   and the action it took). The weights are fitted by maximising the mean log-likelihood of those
   actions under the maximum-entropy policy of ``features @ theta`` in their own MDPs: a ``vmap``
   of ``maxent_jax.trajectory_log_probs`` over the batch of MDPs (padded to one shape), Adam.
3. The learned weights drive the simulator (same planner, learned reward) on held-out seeds,
   next to the expert, a uniformly random policy and always-IDLE: collision rate, mean speed,
   share of time in the right lane, return under highway-env's reward.
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from maxent_jax.cli import discount_factor, nonnegative_float, nonnegative_int, positive_float, positive_int
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.envs import highway as hw
from maxent_jax.likelihood import trajectory_log_probs

METRICS = ("crashed", "mean_speed", "right_lane_share", "return", "steps")


def make_env(env_id: str = "highway-fast-v0", *, duration: Optional[int] = None, render_mode: Optional[str] = None):
    """``gym.make(env_id)`` after ``import highway_env`` (headless unless ``render_mode`` is set)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    config = {} if duration is None else {"duration": int(duration)}
    return gym.make(env_id, render_mode=render_mode, config=config)


def collect(env, policy, seeds: Sequence[int], *, discount: float, progress: bool = False):
    """Drive one episode per seed; returns the list of :class:`~maxent_jax.envs.highway.EpisodeRecord`."""
    records = []
    for i, seed in enumerate(seeds):
        records.append(hw.drive(env, policy, seed=int(seed), discount=discount))
        if progress:
            print(
                f"  episode {i + 1}/{len(seeds)}: {len(records[-1].actions)} steps, crashed={records[-1].crashed}",
                flush=True,
            )
    return records


def demonstration_batch(records):
    """The per-step MDPs and one-step demonstrations of some episodes, stacked for ``vmap``.

    Returns:
      ``(mdps, demos, horizon)``: a batched ``SparseMDP`` (leading axis N = number of decisions,
      padded to one state count), batched ``Demonstrations`` (each with one trajectory of one
      step) and the planning horizon (T - 1; all grids must share T).
    """
    steps, demos = [], []
    for rec in records:
        for step, a in zip(rec.steps, rec.actions):
            s, acts = hw.step_demonstration(step, a)
            d = Demonstrations([s], [acts])
            d.validate(step.mdp)
            steps.append(step)
            demos.append(d)
    if not steps:
        raise ValueError("no decisions recorded: the episodes are empty")
    horizons = {hw.planning_horizon(st) for st in steps}
    if len(horizons) != 1:
        raise ValueError(f"the TTC grids have different time lengths: horizons {sorted(horizons)}")
    mdps = hw.stack_mdps([st.mdp for st in steps])
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *demos)
    return mdps, batch, horizons.pop()


def batch_log_likelihood(theta, mdps, demos, *, horizon: int, discount=1.0, method: str = "causal"):
    """Mean over the batch of log π(a | s) under the MaxEnt policy of ``features @ theta``: a scalar.

    ``mdps`` and ``demos`` carry a leading batch axis (see :func:`demonstration_batch`).
    """

    def one(mdp, demo):
        reward = mdp.features @ theta
        return trajectory_log_probs(mdp, reward, demo, horizon=horizon, discount=discount, method=method)[0]

    return jnp.mean(jax.vmap(one)(mdps, demos))


@partial(jax.jit, static_argnames=("horizon", "method", "steps"))
def _fit(theta0, mdps, demos, learning_rate, l2, discount, *, horizon, method, steps):
    opt = optax.adam(learning_rate)

    def loss(theta):
        ll = batch_log_likelihood(theta, mdps, demos, horizon=horizon, discount=discount, method=method)
        return -ll + 0.5 * l2 * jnp.sum(theta**2)

    def step(carry, _):
        theta, state = carry
        value, grad = jax.value_and_grad(loss)(theta)
        updates, state = opt.update(grad, state, theta)
        return (optax.apply_updates(theta, updates), state), value

    (theta, _), losses = jax.lax.scan(step, (theta0, opt.init(theta0)), None, length=steps)
    return theta, losses


def fit_weights(
    mdps,
    demos,
    *,
    horizon: int,
    discount: float = 1.0,
    method: str = "causal",
    steps: int = 300,
    learning_rate: float = 0.05,
    l2: float = 0.0,
    init=None,
):
    """Maximum-likelihood (MaxEnt IRL) weights over a batch of per-step TTC MDPs.

    Returns:
      ``(theta [K], losses [steps])`` with loss = -mean log-likelihood + l2/2 |theta|^2.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if method not in ("causal", "ziebart2008"):
        raise ValueError(f"method must be 'causal' or 'ziebart2008', got {method!r}")
    K = mdps.features.shape[-1]
    theta0 = jnp.zeros(K, mdps.features.dtype) if init is None else jnp.asarray(init, mdps.features.dtype)
    if theta0.shape != (K,):
        raise ValueError(f"init must have shape [{K}], got {theta0.shape}")
    dtype = mdps.features.dtype
    return _fit(
        theta0,
        mdps,
        demos,
        jnp.asarray(learning_rate, dtype),
        jnp.asarray(l2, dtype),
        jnp.asarray(discount, dtype),
        horizon=int(horizon),
        method=method,
        steps=int(steps),
    )


def summarize(records, *, num_lanes: int) -> dict:
    """Mean and standard error over episodes of each metric in :data:`METRICS`."""
    rows = [hw.episode_metrics(r, num_lanes=num_lanes) for r in records]
    out = {}
    for m in METRICS:
        x = np.array([row[m] for row in rows])
        out[m] = float(x.mean())
        out[m + "_se"] = float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0
    out["episodes"] = len(rows)
    return out


def cosine(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))


def format_table(results: dict) -> str:
    lines = [
        "| policy | episodes | collision rate | mean speed (m/s) | right-lane share | return |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name} | {r['episodes']} | {r['crashed']:.2f} ± {r['crashed_se']:.2f} | "
            f"{r['mean_speed']:.2f} ± {r['mean_speed_se']:.2f} | "
            f"{r['right_lane_share']:.2f} ± {r['right_lane_share_se']:.2f} | "
            f"{r['return']:.2f} ± {r['return_se']:.2f} |"
        )
    return "\n".join(lines)


def run(
    *,
    env_id: str = "highway-fast-v0",
    train_episodes: int = 10,
    eval_episodes: int = 50,
    duration: Optional[int] = None,
    discount: float = 0.8,
    method: str = "causal",
    steps: int = 300,
    learning_rate: float = 0.05,
    l2: float = 0.0,
    seed: int = 0,
    policies: Sequence[str] = ("expert", "learned", "random", "idle"),
    progress: bool = False,
    time_compile: bool = False,
) -> dict:
    """The whole experiment; returns a JSON-able dict (weights, timings, per-policy metrics).

    ``time_compile=True`` fits twice and reports the second (compiled) run apart as ``fit_run``.
    """
    if train_episodes < 1 or eval_episodes < 1:
        raise ValueError("train_episodes and eval_episodes must be >= 1")
    unknown = set(policies) - {"expert", "learned", "random", "idle"}
    if unknown:
        raise ValueError(f"unknown policies {sorted(unknown)}")
    env = make_env(env_id, duration=duration)
    env.reset(seed=seed)
    true_w = hw.reward_weights(env)
    num_lanes = int(env.unwrapped.config["lanes_count"])
    expert = hw.reward_policy(true_w, discount=discount)

    t0 = time.perf_counter()
    train_seeds = [seed + i for i in range(train_episodes)]
    train = collect(env, expert, train_seeds, discount=discount, progress=progress)
    t_record = time.perf_counter() - t0

    mdps, demos, horizon = demonstration_batch(train)
    t0 = time.perf_counter()
    theta, losses = fit_weights(
        mdps, demos, horizon=horizon, discount=discount, method=method, steps=steps, learning_rate=learning_rate, l2=l2
    )
    theta = np.asarray(jax.block_until_ready(theta), dtype=np.float64)
    t_fit = time.perf_counter() - t0
    t_fit_run = None
    if time_compile:
        t0 = time.perf_counter()
        again, _ = fit_weights(
            mdps,
            demos,
            horizon=horizon,
            discount=discount,
            method=method,
            steps=steps,
            learning_rate=learning_rate,
            l2=l2,
        )
        jax.block_until_ready(again)
        t_fit_run = time.perf_counter() - t0
    ll_true = float(
        batch_log_likelihood(
            jnp.asarray(true_w, mdps.features.dtype), mdps, demos, horizon=horizon, discount=discount, method=method
        )
    )

    learned = hw.reward_policy(theta, discount=discount)
    table = {"expert": expert, "learned": learned, "random": hw.random_policy, "idle": hw.idle_policy}
    eval_seeds = [seed + 10_000 + i for i in range(eval_episodes)]
    results, t_eval = {}, {}
    for name in policies:
        t0 = time.perf_counter()
        recs = collect(env, table[name], eval_seeds, discount=discount)
        t_eval[name] = time.perf_counter() - t0
        results[name] = summarize(recs, num_lanes=num_lanes)
    env.close()
    return {
        "env_id": env_id,
        "feature_names": list(hw.FEATURE_NAMES),
        "true_weights": true_w.tolist(),
        "learned_weights": theta.tolist(),
        "cosine_to_true": cosine(theta, true_w),
        "decisions": int(mdps.features.shape[0]),
        "num_states": int(mdps.features.shape[1]),
        "horizon": int(horizon),
        "loss_first_last": [float(losses[0]), float(losses[-1])],
        "log_likelihood_learned": -float(losses[-1]) if l2 == 0 else None,
        "log_likelihood_true_weights": ll_true,
        "seconds": {
            "record": t_record,
            "fit": t_fit,
            "fit_run": t_fit_run,
            **{f"eval_{k}": v for k, v in t_eval.items()},
        },
        "results": results,
        "config": {
            "train_episodes": train_episodes,
            "eval_episodes": eval_episodes,
            "duration": duration,
            "discount": discount,
            "method": method,
            "steps": steps,
            "learning_rate": learning_rate,
            "l2": l2,
            "seed": seed,
        },
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="maxent-jax highway",
        description="MaxEnt IRL on highway-env: record a value-iteration expert on the "
        "time-to-collision MDP, learn the reward weights over the batch of per-step "
        "MDPs, drive the simulator with them and compare with the expert, a random "
        "and an always-IDLE policy.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--env-id",
        default="highway-fast-v0",
        help="highway-env environment id with DiscreteMetaAction (default: %(default)s)",
    )
    p.add_argument(
        "--train-episodes",
        type=positive_int,
        default=10,
        help="expert episodes recorded as demonstrations (default: %(default)s)",
    )
    p.add_argument(
        "--eval-episodes",
        type=positive_int,
        default=50,
        help="held-out episodes per evaluated policy (default: %(default)s)",
    )
    p.add_argument(
        "--duration",
        type=positive_int,
        default=None,
        help="episode length in decisions; None: the environment's (30 for highway-fast-v0)",
    )
    p.add_argument(
        "--discount",
        type=discount_factor,
        default=0.8,
        help="planner discount for the expert, the likelihood and the learned agent (default: %(default)s)",
    )
    p.add_argument(
        "--method",
        choices=("causal", "ziebart2008"),
        default="causal",
        help="soft Bellman backup of the likelihood; identical on these deterministic MDPs (default: %(default)s)",
    )
    p.add_argument("--steps", type=positive_int, default=300, help="Adam steps (default: %(default)s)")
    p.add_argument(
        "--learning-rate", type=positive_float, default=0.05, help="Adam learning rate (default: %(default)s)"
    )
    p.add_argument("--l2", type=nonnegative_float, default=0.0, help="L2 penalty on the weights (default: %(default)s)")
    p.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="training episodes use seeds seed.., evaluation seed+10000.. (default: %(default)s)",
    )
    p.add_argument(
        "--policies",
        default="expert,learned,random,idle",
        help="comma-separated policies to evaluate (default: %(default)s)",
    )
    p.add_argument("--json", default=None, metavar="PATH", help="also write the results as JSON to PATH")
    p.add_argument("--no-progress", action="store_true", help="do not print one line per recorded training episode")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command line entry point (``maxent-jax highway``)."""
    args = _parser().parse_args(argv)
    policies = [s.strip() for s in args.policies.split(",") if s.strip()]
    out = run(
        env_id=args.env_id,
        train_episodes=args.train_episodes,
        eval_episodes=args.eval_episodes,
        duration=args.duration,
        discount=args.discount,
        method=args.method,
        steps=args.steps,
        learning_rate=args.learning_rate,
        l2=args.l2,
        seed=args.seed,
        policies=policies,
        progress=not args.no_progress,
    )
    names = out["feature_names"]
    print(
        f"{out['decisions']} decisions ({out['num_states']} states each, horizon "
        f"{out['horizon']}); fit {out['seconds']['fit']:.1f} s, loss "
        f"{out['loss_first_last'][0]:.4f} -> {out['loss_first_last'][1]:.4f}"
    )
    print("weights:      " + "  ".join(f"{n}={w:+.3f}" for n, w in zip(names, out["true_weights"])))
    print("learned:      " + "  ".join(f"{n}={w:+.3f}" for n, w in zip(names, out["learned_weights"])))
    print(
        f"cosine(learned, true) = {out['cosine_to_true']:.3f}; mean log-lik. of the expert's "
        f"actions: true weights {out['log_likelihood_true_weights']:.4f}"
    )
    print(format_table(out["results"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
