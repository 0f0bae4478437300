"""Learn and evaluate MaxEnt IRL on gymnasium's toy_text environments through the adapter.

    python3 benchmarks/toy_text.py --demos 50 --eval-episodes 500

For each environment: build the MDP with ``maxent_jax.envs.toy_text.toy_text_model`` (transition
rewards as "outcome" features), plan the expert by hard value iteration on the true transition
rewards, record demonstrations by running it in the real environment with ``env.step``, fit a
linear reward with ``maxent_jax.fit`` (causal MaxEnt likelihood), plan with the learned reward,
and run expert, learned and uniformly random policies in the real environment. Also prints the
expected value difference under the true reward, computed in the model, and timings.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import jax
import numpy as np

import maxent_jax as mj
from maxent_jax.envs import toy_text as tt

# (label, env id, make kwargs, success reward, horizon when the env has no time limit, discount)
# FrozenLake pays only at the goal: undiscounted, an optimal finite-horizon agent may arrive at
# the last step, so its expert and IRL use discount 0.99.
ENVS = (
    ("FrozenLake-v1 (slippery)", "FrozenLake-v1", {}, 1.0, None, 0.99),
    ("FrozenLake-v1 (not slippery)", "FrozenLake-v1", {"is_slippery": False}, 1.0, None, 0.99),
    ("CliffWalking-v1", "CliffWalking-v1", {}, None, 100, 1.0),
    ("Taxi-v4", "Taxi-v4", {}, 20.0, None, 1.0),
)


def run_one(
    env_id,
    kwargs,
    *,
    success_reward,
    horizon,
    discount,
    demos,
    eval_episodes,
    steps,
    learning_rate,
    features,
    method,
    seed,
):
    env = gym.make(env_id, **kwargs)
    t0 = time.perf_counter()
    model = tt.toy_text_model(env, features=features)
    t_build = time.perf_counter() - t0
    H = model.horizon or horizon
    mdp = model.mdp
    sparse = mj.SparseMDP.from_dense(mdp)
    reward = np.asarray(model.reward)
    expert = np.asarray(mj.value_iteration(sparse, reward, horizon=H, discount=discount).policy)
    demo = tt.record_demonstrations(env, model, expert, num_episodes=demos, seed=seed, max_steps=H)
    t0 = time.perf_counter()
    res = mj.fit(sparse, demo, horizon=H, discount=discount, method=method, steps=steps, learning_rate=learning_rate)
    learned_reward = jax.block_until_ready(res.reward)
    t_fit = time.perf_counter() - t0
    learned = np.asarray(mj.value_iteration(sparse, learned_reward, horizon=H, discount=discount).policy)
    valid = np.asarray(mdp.mask, float)
    uniform = valid / valid.sum(-1, keepdims=True)
    out = {
        "states": mdp.num_states,
        "actions": mdp.num_actions,
        "horizon": H,
        "demo_steps": int(np.asarray(demo.lengths).sum()),
        "discount": discount,
        "evd": float(mj.expected_value_difference(sparse, reward, learned_reward, horizon=H, discount=discount)),
        "seconds_build": t_build,
        "seconds_fit": t_fit,
        "loss_first_last": [float(res.history.loss[0]), float(res.history.loss[-1])],
    }
    if model.reward_weights is not None:
        out["true_weights"] = dict(zip(model.feature_names, model.reward_weights.tolist()))
        out["learned_weights"] = dict(zip(model.feature_names, np.asarray(res.params).tolist()))
    ev_seed = seed + 100_000
    for name, pol in (("expert", expert), ("learned", learned), ("random", uniform)):
        out[name] = tt.evaluate(
            env, model, pol, num_episodes=eval_episodes, seed=ev_seed, max_steps=H, success_reward=success_reward
        )
    env.close()
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", type=int, default=50, help="expert episodes recorded (default: %(default)s)")
    p.add_argument(
        "--eval-episodes", type=int, default=500, help="real episodes per policy and environment (default: %(default)s)"
    )
    p.add_argument("--steps", type=int, default=300, help="fit steps (default: %(default)s)")
    p.add_argument("--learning-rate", type=float, default=0.1, help="Adam step (default: %(default)s)")
    p.add_argument(
        "--features",
        choices=tt.FEATURE_KINDS,
        default="outcomes",
        help="feature kind of the adapter (default: %(default)s)",
    )
    p.add_argument(
        "--method",
        choices=("causal", "ziebart2008"),
        default="causal",
        help="soft Bellman backup of the likelihood (default: %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="demonstration seeds start here (default: %(default)s)")
    p.add_argument("--only", default=None, help="run only environments whose label contains this")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the results as JSON")
    args = p.parse_args(argv)
    results = {}
    print("| environment | S | demo steps | policy | success | return | length |")
    print("|---|---|---|---|---|---|---|")
    for label, env_id, kwargs, success, horizon, discount in ENVS:
        if args.only and args.only not in label:
            continue
        r = run_one(
            env_id,
            kwargs,
            success_reward=success,
            horizon=horizon,
            discount=discount,
            demos=args.demos,
            eval_episodes=args.eval_episodes,
            steps=args.steps,
            learning_rate=args.learning_rate,
            features=args.features,
            method=args.method,
            seed=args.seed,
        )
        results[label] = r
        for name in ("expert", "learned", "random"):
            e = r[name]
            print(
                f"| {label} | {r['states']} | {r['demo_steps']} | {name} | "
                f"{e['success']:.3f} ± {e['success_se']:.3f} | {e['return']:.2f} ± {e['return_se']:.2f} | "
                f"{e['length']:.1f} |"
            )
    print()
    for label, r in results.items():
        w = ""
        if "learned_weights" in r:
            w = "; learned weights " + ", ".join(f"{k}: {v:+.3f}" for k, v in r["learned_weights"].items())
        print(
            f"{label}: EVD {r['evd']:.4f} (model, true reward, horizon {r['horizon']}, discount {r['discount']}); fit "
            f"{r['seconds_fit']:.2f} s incl. compile, build {r['seconds_build']:.2f} s{w}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
