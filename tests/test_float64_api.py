"""Under ``jax_enable_x64`` every public function and every routing, driving and sweep entry point
runs and returns float64: each test walks one part of the public API on tiny inputs built inside
the float64 switch (``x64``, which restores the flag afterwards) and checks every floating array
it gets back.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

import maxent_jax as mj

T = 3


def _floating_leaves(x, path="out"):
    """(path, dtype) of every floating array in ``x`` (pytrees, dataclasses, dicts, tuples)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        for f in dataclasses.fields(x):
            yield from _floating_leaves(getattr(x, f.name), f"{path}.{f.name}")
        return
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _floating_leaves(v, f"{path}[{k!r}]")
        return
    if isinstance(x, (list, tuple)):
        names = getattr(x, "_fields", None)
        for i, v in enumerate(x):
            yield from _floating_leaves(v, f"{path}.{names[i]}" if names else f"{path}[{i}]")
        return
    if isinstance(x, float):  # a Python float (np.float64 included) is a double
        yield path, np.dtype(type(x)) if isinstance(x, np.floating) else np.dtype(np.float64)
        return
    if isinstance(x, (np.ndarray, jax.Array, np.floating)) and np.issubdtype(np.asarray(x).dtype, np.floating):
        yield path, np.asarray(x).dtype
        return
    leaves = jax.tree_util.tree_leaves(x)
    if len(leaves) != 1 or leaves[0] is not x:
        for i, leaf in enumerate(leaves):
            yield from _floating_leaves(leaf, f"{path}/{i}")


def check64(results: dict):
    """Every floating array of every entry is float64 (and there is at least one per entry)."""
    bad, empty = [], []
    for name, out in results.items():
        leaves = list(_floating_leaves(out, name))
        if not leaves:
            empty.append(name)
        bad += [f"{p}: {d}" for p, d in leaves if d != np.float64]
    assert not bad, "not float64:\n" + "\n".join(bad)
    assert not empty, f"no floating output to check: {empty}"


def _small(sparse=False):
    rng = np.random.default_rng(0)
    S, A = 5, 2
    P = rng.dirichlet(np.ones(S), size=(S, A))
    terminal = np.zeros(S, bool)
    terminal[4] = True
    mdp = mj.TabularMDP(P, np.full(S, 1 / S), features=rng.normal(size=(S, 3)), terminal=terminal)
    return mdp.to_sparse() if sparse else mdp


def test_core_api_returns_float64(x64):
    out = {}
    # the sparse MDP runs the functions whose programs differ on sparse dynamics (the backups,
    # the forward pass, the native kernels' primitives)
    sparse_too = {
        "soft_value_iteration",
        "soft_value_iteration(infinite)",
        "state_visitation",
        "log_likelihood",
        "fit",
        "batched.soft_value_iteration",
        "batched.log_likelihood",
    }
    for kind in ("dense", "sparse"):
        mdp = _small(kind == "sparse")
        assert mdp.features.dtype == jnp.float64
        theta = jnp.asarray([0.5, -0.2, 0.1])
        r = mdp.features @ theta
        rs = jnp.stack([r, 2 * r])
        sv = mj.soft_value_iteration(mdp, r, horizon=T)
        stat = mj.soft_value_iteration(mdp, r, horizon=None, discount=0.9)
        pols = jnp.stack([sv.policy] * 2)
        demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, sv.policy, num_trajectories=4)
        om = mj.demonstration_occupancy(mdp, demos, horizon=T)
        bias, mlp = mj.linear_reward(bias=True), mj.mlp_reward((4,))
        calls = {
            "soft_value_iteration": lambda: sv,
            "soft_value_iteration(infinite)": lambda: stat,
            "soft_value_iteration(goal)": lambda: mj.soft_value_iteration(mdp, r, horizon=T, boundary="goal"),
            "value_iteration": lambda: mj.value_iteration(mdp, r, horizon=T),
            "state_visitation": lambda: mj.state_visitation(mdp, sv.policy),
            "state_action_visitation": lambda: mj.state_action_visitation(mdp, sv.policy),
            "discounted_occupancy": lambda: mj.discounted_occupancy(mdp, stat.policy, discount=0.9),
            "discounted_state_action_occupancy": lambda: mj.discounted_state_action_occupancy(
                mdp, stat.policy, discount=0.9
            ),
            "feature_expectations": lambda: mj.feature_expectations(mdp, sv.policy),
            "log_likelihood": lambda: mj.log_likelihood(mdp, r, demos, horizon=T),
            "trajectory_log_probs": lambda: mj.trajectory_log_probs(mdp, r, demos, horizon=T),
            "policy_evaluation": lambda: mj.policy_evaluation(mdp, sv.policy, r),
            "expected_value_difference": lambda: mj.expected_value_difference(mdp, r, -r, horizon=T),
            "demonstration_occupancy": lambda: om,
            "loss_and_grad": lambda: mj.loss_and_grad(mdp, demos, theta, horizon=T),
            "fit": lambda: mj.fit(mdp, demos, horizon=T, steps=3),
            "fit(occupancy, lbfgs)": lambda: mj.fit(
                mdp, om, horizon=T, gradient="feature_matching", optimizer=optax.lbfgs(), steps=2
            ),
            "fit(linear_reward(bias), restarts)": lambda: mj.fit(
                mdp, demos, horizon=T, steps=2, restarts=2, reward_model=bias
            ),
            "fit(mlp_reward)": lambda: mj.fit(mdp, demos, horizon=T, steps=2, reward_model=mlp),
            "standard_errors": lambda: mj.standard_errors(mdp, demos, theta, horizon=T, l2=1.0),
            "batched.soft_value_iteration": lambda: mj.batched.soft_value_iteration(mdp, rs, horizon=T),
            "batched.state_visitation": lambda: mj.batched.state_visitation(mdp, pols),
            "batched.state_action_visitation": lambda: mj.batched.state_action_visitation(mdp, pols),
            "batched.trajectory_log_probs": lambda: mj.batched.trajectory_log_probs(mdp, rs, demos, horizon=T),
            "batched.log_likelihood": lambda: mj.batched.log_likelihood(mdp, rs, demos, horizon=T),
        }
        out |= {f"{kind}.{name}": call() for name, call in calls.items() if kind == "dense" or name in sparse_too}
    check64(out)
    # the walk covers every public function (sample_demonstrations returns integers; the reward
    # models are fitted above)
    covered = {k.split(".", 1)[1].split("(")[0] for k in out} | {"sample_demonstrations", "linear_reward", "mlp_reward"}
    public = {n for n in mj.__all__ if callable(getattr(mj, n)) and not isinstance(getattr(mj, n), type)}
    assert public <= covered, public - covered
    assert {f"batched.{n}" for n in mj.batched.__all__} <= covered


def test_sweep_returns_float64(x64):
    from maxent_jax.sweep import sweep

    mdp = _small()
    sv = mj.soft_value_iteration(mdp, mdp.features @ jnp.asarray([0.5, -0.2, 0.1]), horizon=T)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, sv.policy, num_trajectories=4)
    res = sweep(mdp, demos, horizon=T, learning_rate=[0.05, 0.1], steps=3)
    check64(
        {
            "sweep.params": res.params,
            "sweep.reward": res.reward,
            "sweep.history": res.history,
            "sweep.opt_state": res.opt_state,
        }
    )
    # the rows' metrics are Python floats (float64)
    assert all(
        isinstance(v, float)
        for row in res.rows
        for k, v in row.items()
        if k not in res.grid and isinstance(v, (float, np.floating))
    )


def test_routing_returns_float64(x64):
    from maxent_jax import routing as R

    net = R.make_city(3, 3, seed=0)
    feats = R.route_features(net)
    drivers = R.simulate_drivers(feats, num_drivers=2, seed=0)
    trips = R.simulate_trips(net, feats, drivers, num_trips=4, min_steps=2, seed=0)
    H = R.choose_horizon(trips)
    from maxent_jax.routing.maxent import initial_costs

    theta = initial_costs(feats)
    cost = R.linear_costs(theta, feats)
    origins, goals = trips.origins, trips.destinations
    candidates = np.unique(goals)
    fitted = R.fit_maxent(net, feats, trips, steps=2)
    out = {
        "route_mdp": R.route_mdp(feats),
        "initial_costs": theta,
        "linear_costs": cost,
        "time_costs": R.time_costs(feats),
        "fit_maxent": fitted,
        "fit_maxent(adam)": R.fit_maxent(net, feats, trips, steps=2, optimizer="adam"),
        "maxent_log_probs": R.maxent_log_probs(fitted.theta, feats, net, trips),
        "maxent_covariance": R.maxent_covariance(fitted.theta, feats, net, trips),
        "fit_mmp": R.fit_mmp(net, feats, trips, steps=2),
        "fit_action": R.fit_action(net, feats, trips, steps=2),
        "action_route_log_probs": R.action_route_log_probs(theta, feats, net, trips),
        "candidate_log_partitions": R.candidate_log_partitions(theta, feats, candidates, horizon=H),
        "destination_accuracy": R.destination_accuracy(
            theta,
            net,
            feats,
            trips,
            candidates,
            np.full(candidates.size, 1 / candidates.size),
            fractions=(0.0, 0.5),
            horizon=H,
        ),
        "costs_in_seconds": R.costs_in_seconds(theta, feats),
        "seconds_standard_errors": R.seconds_standard_errors(theta, np.eye(theta.size), feats),
    }
    best = R.best_routes(feats, cost, origins, goals, horizon=H)
    action = R.action_best_routes(theta, feats, origins, goals, horizon=H)
    assert len(best) == len(action) == len(trips)
    matches = R.route_matches(trips.routes, best, net)
    out["route_matches"] = matches
    out["route_match"] = R.route_match(trips.routes[0], action[0], net.length)
    out["summarize"] = R.summarize(matches, out["maxent_log_probs"])
    logz = out["candidate_log_partitions"]
    out["destination_posterior"] = R.destination_posterior(
        logz, candidates, np.full(candidates.size, 0.5), trips.routes[0][:2]
    )
    check64(out)
    # the walk covers every public routing function that computes floats: the rest build or read
    # data (networks, trips, files) or return integers
    data = {
        "city_for_size",
        "from_records",
        "load_helsinki",
        "load_sumo",
        "load_trips",
        "make_batch",
        "make_city",
        "make_trips",
        "popular_destinations",
        "route_features",
        "save_trips",
        "simulate_drivers",
        "simulate_trips",
        "trips_from_matched",
        "validate_trips",
        "choose_horizon",
    }
    public = {n for n in R.__all__ if callable(getattr(R, n)) and not isinstance(getattr(R, n), type)}
    covered = {k.split("(")[0] for k in out} | {"best_routes", "action_best_routes"}
    assert public - data <= covered, (public - data) - covered


def test_envs_and_experiments_return_float64(x64):
    from maxent_jax.envs import binaryworld, gridworld, highway as hw, intersection as ix, objectworld
    from maxent_jax.experiments import highway as hexp, intersection as iexp

    out = {}
    for name, mdp in {
        "gridworld": gridworld(3),
        "objectworld": objectworld.objectworld(4, num_objects=3).to_mdp(),
        "binaryworld": binaryworld.binaryworld(4).to_mdp(),
    }.items():
        out[name] = mdp
    env = ix.intersection()
    imdp = env.to_mdp()
    out["intersection.to_mdp"] = imdp
    demos, _ = iexp.demonstrations(env, num=3, horizon=8)
    w = jnp.asarray([1.0, -1.0])
    out["intersection.soft_policy"] = iexp.soft_policy(env, w, horizon=8, method="causal")
    out["intersection.planner_policy"] = iexp.planner_policy(env, w, horizon=8)
    out["intersection.lookahead_policy"] = iexp.lookahead_policy(env, w)
    out["intersection.learn"] = iexp.learn(env, demos, method="causal", horizon=8, steps=2, restarts=2)

    rng = np.random.default_rng(0)
    arrays = [hw.ttc_arrays(rng.choice([0.0, 0.5, 1.0], size=(2, 2, 4)), 0, 0) for _ in range(2)]
    mdps = hw.stack_mdps([hw.arrays_to_mdp(a) for a in arrays])
    hdemos = [mj.Demonstrations([[a.state, int(a.successors[a.state, hw.IDLE])]], [[hw.IDLE]]) for a in arrays]
    hdemos = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *hdemos)
    out["highway.stack_mdps"] = mdps
    out["highway.batch_log_likelihood"] = hexp.batch_log_likelihood(jnp.zeros(4), mdps, hdemos, horizon=3)
    out["highway.fit_weights"] = hexp.fit_weights(mdps, hdemos, horizon=3, steps=2)
    check64(out)
