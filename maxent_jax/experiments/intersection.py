"""The thesis' traffic-light intersection: learn the two weights, then drive seen and unseen roads.

``maxent-jax intersection`` (or ``python3 -m maxent_jax.experiments.intersection``) runs:

1. 199 expert demonstrations on scenario 1 (the expert brakes whenever a red light is observed);
   by default recorded as in the thesis' data, where every red light was seen from the first
   state in which it could be seen (``--brake-from first_view``).
2. ``maxent_jax.fit`` with ``method="ziebart2008"`` (the thesis' algorithm) and ``"causal"``,
   linear reward on the features ("red", "distance"); the weights are printed, ± their standard
   errors (``maxent_jax.standard_errors``), beside the thesis' (6.25, -138.11). The ziebart2008
   likelihood is not concave on this stochastic MDP, so each fit runs ``fit(..., restarts=4)``
   around (1, -1) (starts 1..3 add ``2 · N(0, 1)`` noise) and keeps the best: from the thesis'
   start (0.2, 0.2), and from 4 restarts around it (key 0), every start ends in the wrong-sign
   basin (mean log-likelihood -148.21, spread 0.001).
3. Three agents per learned reward, each a deterministic stationary policy:
   ``lookahead`` (the thesis' section 5.2 rule: pick the action whose expected next-state reward
   is largest), ``planner`` (the optimal policy of the learned reward by value iteration over the
   horizon, first row, i.e. receding horizon); plus ``sampled`` (the stochastic MaxEnt policy
   itself, time-indexed).
4. Many simulated runs on scenario 1 and on scenario 2 (another route length and light position):
   red-light violation rate, arrival time and stops for the expert and every agent, and where
   each agent brakes at a red light (at once, or at the last position before the light).

Use ``--variants`` to rerun the learning with what the notebook shows changes the behaviour:
demonstrations that brake from several distances, and the extra feature ``red_gap``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Optional, Sequence

import numpy as np

from maxent_jax.cli import nonnegative_int, positive_float, positive_int
from maxent_jax.envs import intersection as ix

METHODS = ("ziebart2008", "causal")
AGENTS = ("lookahead", "planner", "sampled")
START = (1.0, -1.0)
RESTARTS = 4
RESTART_SCALE = 2.0


# --------------------------------------------------------------------------------------------
# Learning


def demonstrations(
    env: ix.Intersection, *, num: int = 199, horizon: int = 400, seed: int = 1, brake_from: str = "first_view"
):
    """Expert demonstrations as ``(maxent_jax.Demonstrations, Rollouts)``.

    ``brake_from="first_view"``: a light seen green stays green (the thesis' data);
    ``"several"``: the model's own light dynamics, so a green light may turn red while the
    vehicle approaches and the expert brakes from several distances.
    """
    import maxent_jax as mj

    if brake_from not in ("first_view", "several"):
        raise ValueError(f"demonstrations: brake_from must be 'first_view' or 'several', got {brake_from!r}")
    ro = ix.rollout(
        env,
        ix.expert_policy(env),
        num_runs=num,
        max_steps=horizon,
        seed=seed,
        demo_dynamics="first_view" if brake_from == "first_view" else "model",
    )
    return mj.Demonstrations(ro.states, ro.actions, ro.lengths), ro


def learn(
    env: ix.Intersection,
    demos,
    *,
    method: str,
    horizon: int,
    steps: int = 300,
    learning_rate: float = 0.1,
    starts: Optional[Sequence[Sequence[float]]] = None,
    restarts: int = RESTARTS,
    seed: int = 0,
) -> dict:
    """Fit a linear reward with ``maxent_jax.fit`` from several starts; keep the best likelihood.

    By default one ``fit(..., restarts=restarts, restart_scale=2, key=PRNGKey(seed))`` around
    ``START`` (1, -1) (0 for further features); with ``starts`` one fit from each.
    Returns a dict: ``weights`` (best, NumPy ``[K]``), ``standard_errors`` (``[K]``, from
    ``maxent_jax.standard_errors`` at the best weights; None where the observed information is
    singular or not positive definite, with the reason in ``standard_errors_note``),
    ``log_likelihood`` (mean per demonstration), ``starts`` (a list of ``(start, weights,
    log_likelihood)`` for every start), ``spread`` (max - min of the starts' final objectives),
    ``seconds``.
    """
    import warnings

    import jax
    import jax.numpy as jnp

    import maxent_jax as mj

    mdp = env.to_mdp()
    K = len(env.feature_names)
    tried = []
    t0 = time.perf_counter()
    if starts is None:
        start = jnp.asarray(START + (0.0,) * (K - len(START)), mdp.features.dtype)
        with warnings.catch_warnings():  # the starts disagree (two basins): reported as spread
            warnings.simplefilter("ignore", mj.RestartsWarning)
            res = mj.fit(
                mdp,
                demos,
                horizon=horizon,
                method=method,
                params=start,
                learning_rate=learning_rate,
                steps=steps,
                restarts=int(restarts),
                restart_scale=RESTART_SCALE,
                key=jax.random.PRNGKey(seed),
            )
        R = res.restarts
        for k in range(int(restarts)):
            tried.append(
                (
                    np.asarray(R.starts[k], np.float64).tolist(),
                    np.asarray(R.params[k], np.float64).tolist(),
                    float(R.log_likelihood[k]),
                )
            )
        best = tried[int(R.best)]
        spread = float(R.spread)
    else:
        spread = None
    for start in starts or ():
        start = np.asarray(start, dtype=np.float64)
        if start.shape != (K,):
            raise ValueError(f"learn: each start must have {K} weights ({env.feature_names}), got {start.shape}")
        res = mj.fit(
            mdp,
            demos,
            horizon=horizon,
            method=method,
            params=jnp.asarray(start),
            learning_rate=learning_rate,
            steps=steps,
        )
        w = np.asarray(res.params, dtype=np.float64)
        ll = float(mj.log_likelihood(mdp, jnp.asarray(env.features @ w), demos, horizon=horizon, method=method))
        tried.append((start.tolist(), w.tolist(), ll))
    if spread is None:
        best = max(tried, key=lambda t: t[2])
        lls = [t[2] for t in tried]
        spread = max(lls) - min(lls)
    try:  # the inverse observed information of the demonstrations' total log-likelihood
        # checkpoint_every=None: S·A·T is small here, and storing every step compiles faster
        se = np.asarray(
            mj.standard_errors(mdp, demos, jnp.asarray(best[1]), horizon=horizon, method=method, checkpoint_every=None),
            dtype=np.float64,
        )
        se_note = None
    except ValueError as err:  # ziebart2008 is not concave here: the best start may be no maximum
        se, se_note = None, str(err)
    return {
        "method": method,
        "weights": np.asarray(best[1]),
        "standard_errors": se,
        "standard_errors_note": se_note,
        "log_likelihood": best[2],
        "starts": tried,
        "spread": spread,
        "seconds": time.perf_counter() - t0,
    }


# --------------------------------------------------------------------------------------------
# Agents


def lookahead_policy(env: ix.Intersection, weights) -> np.ndarray:
    """The thesis' agent (section 5.2): in each state pick the action with the largest expected
    reward of the next state, Σ_s' P(s'|s, a) R(s'), R = features @ weights. ``[S, A]`` one-hot."""
    r = env.features @ np.asarray(weights, dtype=np.float64)
    return ix.greedy_policy(env.transitions @ r)


def planner_policy(env: ix.Intersection, weights, *, horizon: int) -> np.ndarray:
    """Optimal policy of the learned reward (``maxent_jax.value_iteration`` over ``horizon``
    steps), first row, used as a stationary (receding-horizon) policy. ``[S, A]`` one-hot."""
    import jax.numpy as jnp

    import maxent_jax as mj

    mdp = env.to_mdp()
    vals = mj.value_iteration(mdp, jnp.asarray(env.features @ np.asarray(weights)), horizon=horizon)
    return ix.greedy_policy(np.asarray(vals.q[0]))


def soft_policy(env: ix.Intersection, weights, *, horizon: int, method: str) -> np.ndarray:
    """The learned MaxEnt policy ``[T, S, A]`` (``maxent_jax.soft_value_iteration``)."""
    import jax.numpy as jnp

    import maxent_jax as mj

    mdp = env.to_mdp()
    sv = mj.soft_value_iteration(mdp, jnp.asarray(env.features @ np.asarray(weights)), horizon=horizon, method=method)
    return np.asarray(sv.policy, dtype=np.float64)


def agents(env: ix.Intersection, weights, *, method: str, horizon: int) -> dict:
    """``{"lookahead", "planner": [S, A] one-hot, "sampled": [T, S, A]}`` for a learned reward."""
    return {
        "lookahead": lookahead_policy(env, weights),
        "planner": planner_policy(env, weights, horizon=horizon),
        "sampled": soft_policy(env, weights, horizon=horizon, method=method),
    }


def behaviour(env: ix.Intersection, policy) -> str:
    """One phrase for where a deterministic stationary policy brakes while the light is red."""
    cells = ix.brake_profile(env, policy)["red_brake_cells"]
    all_cells = list(range(env.view_cell, env.stop_cell + 1))
    if not cells:
        return "never brakes at red (crosses on red)"
    if cells == [env.stop_cell]:
        return "drives to the last position before the light and waits"
    if cells == all_cells:
        return "brakes as soon as red is seen"
    if cells == all_cells[:-1]:
        return "brakes as soon as red is seen, but drives on red from the last cell"
    return (
        f"brakes at red at {len(cells)} of {len(all_cells)} cells, the first "
        f"{env.stop_cell - cells[0]} cells before the light"
    )


# --------------------------------------------------------------------------------------------
# Evaluation


def evaluate(env: ix.Intersection, policies: dict, *, num_runs: int, max_steps: int, seed: int) -> dict:
    """``{name: Rollouts.summary() + behaviour}`` over ``num_runs`` simulated runs each."""
    out = {}
    for k, (name, pol) in enumerate(policies.items()):
        ro = ix.rollout(env, pol, num_runs=num_runs, max_steps=max_steps, seed=seed + 1000 * k)
        row = ro.summary()
        pol = np.asarray(pol)
        row["behaviour"] = "stochastic" if pol.ndim == 3 else behaviour(env, pol)
        out[name] = row
    return out


def run(
    *,
    scenario_1: ix.IntersectionConfig = ix.SCENARIO_1,
    scenario_2: ix.IntersectionConfig = ix.SCENARIO_2,
    feature_names: Sequence[str] = ix.THESIS_FEATURES,
    num_demos: int = 199,
    horizon: int = 400,
    brake_from: str = "first_view",
    methods: Sequence[str] = METHODS,
    steps: int = 300,
    learning_rate: float = 0.1,
    starts=None,
    num_runs: int = 1000,
    seed: int = 1,
) -> dict:
    """The whole experiment; returns a JSON-able dict (see the module docstring)."""
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"run: unknown method {m!r}; choose from {METHODS}")
    env1 = ix.intersection(scenario_1, feature_names=feature_names)
    env2 = ix.intersection(scenario_2, feature_names=feature_names)
    demos, ro = demonstrations(env1, num=num_demos, horizon=horizon, seed=seed, brake_from=brake_from)
    result = {
        "scenario_1": env1.describe(),
        "scenario_2": env2.describe(),
        "features": list(feature_names),
        "horizon": horizon,
        "brake_from": brake_from,
        "demonstrations": {
            "num": int(num_demos),
            "saw_red": int(ro.saw_red.sum()),
            "mean_length": float(ro.lengths.mean()),
        },
        "thesis_weights": list(ix.THESIS_WEIGHTS),
        "learned": {},
        "scenarios": {},
    }
    policies = {1: {"expert": ix.expert_policy(env1)}, 2: {"expert": ix.expert_policy(env2)}}
    for method in methods:
        fit = learn(
            env1, demos, method=method, horizon=horizon, steps=steps, learning_rate=learning_rate, starts=starts
        )
        w = fit["weights"]
        se = fit["standard_errors"]
        result["learned"][method] = {
            "weights": w.tolist(),
            "standard_errors": None if se is None else se.tolist(),
            "standard_errors_note": fit["standard_errors_note"],
            "log_likelihood": fit["log_likelihood"],
            "starts": fit["starts"],
            "seconds": fit["seconds"],
        }
        for k, env in ((1, env1), (2, env2)):
            for name, pol in agents(env, w, method=method, horizon=horizon).items():
                policies[k][f"{method}/{name}"] = pol
    for k, env in ((1, env1), (2, env2)):
        result["scenarios"][k] = evaluate(env, policies[k], num_runs=num_runs, max_steps=horizon, seed=seed + 10 * k)
    return result


def format_result(result: dict) -> str:
    lines = [
        f"scenario 1: {result['scenario_1']}",
        f"scenario 2: {result['scenario_2']}",
        f"demonstrations: {result['demonstrations']['num']} "
        f"({result['demonstrations']['saw_red']} saw a red light; brake_from={result['brake_from']})",
        f"features: {', '.join(result['features'])}; thesis weights (red, distance): {result['thesis_weights']}",
    ]
    for method, r in result["learned"].items():
        se = r.get("standard_errors") or [None] * len(r["weights"])
        w = ", ".join(f"{x:.3f}" + ("" if e is None else f" ± {e:.3f}") for x, e in zip(r["weights"], se))
        lines.append(
            f"{method:12s} weights ({w})  log-likelihood {r['log_likelihood']:.3f}  "
            f"[{len(r['starts'])} starts, {r['seconds']:.1f} s]"
        )
        if r.get("standard_errors_note"):
            lines.append(f"{'':12s} no standard errors: {r['standard_errors_note']}")
    for k, table in result["scenarios"].items():
        lines.append(f"\nscenario {k}: {'agent':24s} violation  arrival_s  stops  stopped_s  behaviour")
        for name, row in table.items():
            lines.append(
                f"            {name:24s} {row['red_light_violation_rate']:9.3f}  "
                f"{row['mean_arrival_time_s']:9.2f}  {row['mean_stops']:5.2f}  "
                f"{row['mean_stopped_time_s']:9.2f}  {row['behaviour']}"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Command line


def _config(route, light, view) -> ix.IntersectionConfig:
    return ix.IntersectionConfig(route_length_m=route, light_m=light, view_distance_m=view).validate()


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="maxent-jax intersection",
        description="The thesis' traffic-light intersection (Bonsu): learn the weights of 'red "
        "light observed' and 'remaining distance' with ziebart2008 and causal MaxEnt "
        "IRL, then simulate the expert and the learned agents on the seen "
        "intersection (scenario 1) and an unseen one (scenario 2).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    s1, s2 = ix.SCENARIO_1, ix.SCENARIO_2
    p.add_argument("--demos", type=positive_int, default=199, help="number of expert demonstrations")
    p.add_argument("--horizon", type=positive_int, default=400, help="decisions per trajectory / planning horizon")
    p.add_argument(
        "--brake-from",
        choices=("first_view", "several"),
        default="first_view",
        help="first_view: every red light is seen from the first position it can be (the thesis' data); "
        "several: the model's light dynamics, so the expert brakes from several distances",
    )
    p.add_argument(
        "--features", default="red,distance", help="comma-separated feature names from red, distance, red_gap"
    )
    p.add_argument("--methods", default="ziebart2008,causal", help="comma-separated fit methods")
    p.add_argument("--steps", type=positive_int, default=300, help="Adam steps per start")
    p.add_argument("--lr", type=positive_float, default=0.1, help="Adam learning rate")
    p.add_argument("--runs", type=positive_int, default=1000, help="simulated runs per agent and scenario")
    p.add_argument("--seed", type=nonnegative_int, default=1, help="random seed of demonstrations and simulations")
    p.add_argument("--route-1", type=positive_float, default=s1.route_length_m, help="scenario 1 route length in m")
    p.add_argument("--light-1", type=positive_float, default=s1.light_m, help="scenario 1 stop-line position in m")
    p.add_argument("--view-1", type=positive_float, default=s1.view_distance_m, help="scenario 1 view distance in m")
    p.add_argument("--route-2", type=positive_float, default=s2.route_length_m, help="scenario 2 route length in m")
    p.add_argument("--light-2", type=positive_float, default=s2.light_m, help="scenario 2 stop-line position in m")
    p.add_argument("--view-2", type=positive_float, default=s2.view_distance_m, help="scenario 2 view distance in m")
    p.add_argument("--json", default=None, help="also write the full result as JSON to this path")
    args = p.parse_args(argv)
    features = tuple(f.strip() for f in args.features.split(",") if f.strip())
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    try:
        result = run(
            scenario_1=_config(args.route_1, args.light_1, args.view_1),
            scenario_2=_config(args.route_2, args.light_2, args.view_2),
            feature_names=features,
            num_demos=args.demos,
            horizon=args.horizon,
            brake_from=args.brake_from,
            methods=methods,
            steps=args.steps,
            learning_rate=args.lr,
            num_runs=args.runs,
            seed=args.seed,
        )
    except ValueError as err:
        p.error(str(err))
    print(format_result(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
