"""Tests for maxent_jax.sweep: every grid point equals its own separate ``fit``.

The module runs in float64: a sweep point and its separate ``fit`` are the same arithmetic in a
different program (vmapped vs not), so they differ only in reduction order, ~1e-16 relative per
step; after a few Adam steps that stays far below the 1e-10 the comparisons allow, on any CPU.
"""

import itertools

import jax
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax.sweep import GRID_COLUMNS, sweep

T = 4
STEPS = 6


def _mdp(seed, slip=0.0):
    rng = np.random.default_rng(seed)
    S, A = 5, 2
    P = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))
    return mj.TabularMDP(P, rng.dirichlet(np.ones(S)), features=rng.normal(size=(S, 3)))


def _demos(mdp, seed, n=30):
    theta = np.array([1.0, -1.0, 0.5])
    expert = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T)
    return mj.sample_demonstrations(jax.random.PRNGKey(seed), mdp, expert.policy, num_trajectories=n)


@pytest.fixture(scope="module", autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def problem(float64):
    mdp = _mdp(0)
    return mdp, _demos(mdp, 0), _demos(mdp, 1)


def _scaled(model, temp):
    return mj.RewardModel(model.init, lambda p, f: model.apply(p, f) / temp)


def test_every_grid_point_equals_a_separate_fit(problem):
    mdp, demos, held_out = problem
    true_r = mdp.features @ np.array([1.0, -1.0, 0.5])
    lrs, l2s, temps = [0.05, 0.2], [0.0, 0.5], [1.0, 2.0]
    res = sweep(
        mdp,
        demos,
        horizon=T,
        learning_rate=lrs,
        l2=l2s,
        temperature=temps,
        seeds=[0],
        steps=STEPS,
        true_reward=true_r,
        eval_demos=held_out,
    )
    assert len(res.rows) == 8
    assert res.history.loss.shape == (8, STEPS)
    assert res.params.shape == (8, 3)
    # grid order: MDP outermost, then learning rate, l2, temperature, seed
    expected = list(itertools.product([0], lrs, l2s, temps, [0]))
    assert [tuple(r[c] for c in GRID_COLUMNS) for r in res.rows] == expected
    base = mj.linear_reward()
    for temp in temps:
        model = _scaled(base, temp)  # one model per temperature: fit compiles once for each
        for i, (_, lr, l2, tau, _) in enumerate(expected):
            if tau != temp:
                continue
            ref = mj.fit(mdp, demos, horizon=T, reward_model=model, learning_rate=lr, l2=l2, steps=STEPS)
            np.testing.assert_allclose(res.params[i], ref.params, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(res.history.loss[i], ref.history.loss, rtol=1e-10)
            np.testing.assert_allclose(res.reward[i], ref.reward, rtol=1e-10, atol=1e-12)
            row = res.rows[i]
            assert row["final_loss"] == pytest.approx(float(ref.history.loss[-1]), rel=1e-10)
            assert row["final_grad_norm"] == pytest.approx(float(ref.history.grad_norm[-1]), rel=1e-10, abs=1e-12)
            ll = mj.log_likelihood(mdp, ref.reward, held_out, horizon=T)
            assert row["eval_log_likelihood"] == pytest.approx(float(ll), rel=1e-10)
            evd = mj.expected_value_difference(mdp, true_r, ref.reward, horizon=T)
            assert row["evd"] == pytest.approx(float(evd), rel=1e-10, abs=1e-12)
    # the temperature really scales the reward the model plans with
    np.testing.assert_allclose(
        res.reward,
        np.einsum("bk,sk->bs", res.params, mdp.features) / res.grid["temperature"][:, None],
        rtol=1e-12,
        atol=1e-12,
    )
    best = res.best("eval_log_likelihood", mode="max")
    assert best["eval_log_likelihood"] == max(r["eval_log_likelihood"] for r in res.rows)
    ax = res.plot(x="learning_rate", y="final_loss", hue="temperature")
    assert len(ax.lines) == 2
    table = res.table
    try:
        import pandas as pd
    except ImportError:  # pandas is optional: the table is then the list of rows
        assert table is res.rows
    else:
        assert isinstance(table, pd.DataFrame) and len(table) == 8
        assert table["final_loss"].tolist() == [r["final_loss"] for r in res.rows]


def test_mdp_axis_and_chunked_progress(problem):
    mdp0, demos0, _ = problem
    mdp1 = _mdp(1)
    demos1 = _demos(mdp1, 2)
    res = sweep(
        [mdp0, mdp1],
        [demos0, demos1],
        horizon=T,
        learning_rate=[0.1],
        seeds=[0, 1],
        steps=STEPS,
        chunk_steps=2,
        progress=True,
    )
    assert [r["mdp"] for r in res.rows] == [0, 0, 1, 1]
    assert [r["seed"] for r in res.rows] == [0, 1, 0, 1]
    model = _scaled(mj.linear_reward(), 1.0)  # one model object: fit compiles once
    for i, (m, d) in enumerate([(mdp0, demos0), (mdp1, demos1)]):
        ref = mj.fit(m, d, horizon=T, learning_rate=0.1, steps=STEPS, reward_model=model)
        i = 2 * i
        np.testing.assert_allclose(res.params[i], ref.params, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(res.history.loss[i], ref.history.loss, rtol=1e-10)
    # a linear reward starts at zero whatever the seed: seeds 0 and 1 agree
    np.testing.assert_allclose(res.params[0], res.params[1])


def test_seeds_initialise_mlp_rewards_differently(problem):
    mdp, demos, _ = problem
    model = mj.mlp_reward((4,))
    res = sweep(mdp, demos, horizon=T, learning_rate=0.05, seeds=[0, 7], steps=2, reward_model=model)
    w0 = jax.tree_util.tree_leaves(res.params)[0]
    assert not np.allclose(w0[0], w0[1])
    init7 = model.init(jax.random.PRNGKey(7), mdp.features)
    ref = mj.fit(mdp, demos, horizon=T, learning_rate=0.05, steps=2, params=init7, reward_model=_scaled(model, 1.0))
    np.testing.assert_allclose(res.history.loss[1], ref.history.loss, rtol=1e-10)
    # (the output bias is left out: a constant reward offset leaves the policy unchanged, so its
    # gradient is round-off noise that Adam normalises to full-size steps)
    leaves = jax.tree_util.tree_leaves(res.params)[:-1]
    for a, b in zip(leaves, jax.tree_util.tree_leaves(ref.params)[:-1]):
        np.testing.assert_allclose(a[1], b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(learning_rate=[]), "learning_rate"),
        (dict(learning_rate=[0.1, -0.1]), "learning_rate must be > 0"),
        (dict(l2=[-1.0]), "l2 must be >= 0"),
        (dict(temperature=[0.0]), "temperature must be > 0"),
        (dict(temperature=[np.nan]), "NaN"),
        (dict(seeds=[0.5]), "seeds"),
        (dict(seeds=[-1]), "seeds"),
        (dict(steps=0), "steps"),
        (dict(steps=6, chunk_steps=4), "divide"),
        (dict(method="nope"), "method"),
        (dict(gradient="nope"), "gradient"),
        (dict(horizon=0), "horizon"),
        (dict(eval_demos=[None]), "list but mdp is a single MDP"),
    ],
)
def test_bad_input_raises_value_error(problem, kwargs, match):
    mdp, demos, _ = problem
    args = dict(horizon=T, steps=2)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sweep(mdp, demos, **args)


def test_mdps_that_do_not_stack_are_rejected(problem):
    mdp, demos, _ = problem
    rng = np.random.default_rng(3)
    other = mj.TabularMDP(rng.dirichlet(np.ones(4), size=(4, 2)), np.full(4, 0.25), features=rng.normal(size=(4, 3)))
    other_demos = mj.Demonstrations(np.zeros((30, T + 1), int), np.zeros((30, T), int))
    with pytest.raises(ValueError, match="one shape"):
        sweep([mdp, other], [demos, other_demos], horizon=T, steps=2)
    with pytest.raises(ValueError, match="list of 2"):
        sweep([mdp, mdp], [demos], horizon=T, steps=2)
    no_features = mj.TabularMDP(np.asarray(mdp.transitions), np.asarray(mdp.initial))
    with pytest.raises(ValueError, match="features"):
        sweep(no_features, demos, horizon=T, steps=2)


def test_per_trajectory_goals_are_rejected_not_ignored():
    # A vmapped fit cannot group trajectories by goal: sweep must say so, not drop the goals.
    succ = np.array([[[1], [0]], [[2], [0]], [[3], [1]], [[3], [2]]])
    mdp = mj.SparseMDP(succ, np.ones((4, 2, 1)), np.full(4, 0.25), features=np.eye(4))
    demos = mj.Demonstrations(np.array([[0, 1, 2, 3]]), np.array([[0, 0, 0]]), goals=np.array([3]))
    with pytest.raises(ValueError, match=r"goals=\) are not supported"):
        sweep(mdp, demos, horizon=4, boundary="goal", learning_rate=[0.1], steps=2)


def test_sweep_takes_what_fit_takes_and_reports_finite(problem):
    """A plain reward_fn with params=, an optimizer, and a finite column."""
    import jax.numpy as jnp
    import optax

    mdp, demos, _ = problem

    def reward_fn(p, f):  # a plain function, as fit accepts
        return f @ p["w"] + 0.0 * jnp.sqrt(p["c"])

    start = {"w": jnp.asarray([0.1, 0.0, -0.1]), "c": jnp.asarray(1.0)}
    opt = optax.sgd(0.1)
    res = sweep(mdp, demos, horizon=T, reward_model=reward_fn, params=start, optimizer=opt, l2=[0.0, 0.5], steps=STEPS)
    for i, l2 in enumerate([0.0, 0.5]):
        ref = mj.fit(mdp, demos, horizon=T, reward_model=reward_fn, params=start, optimizer=opt, l2=l2, steps=STEPS)
        np.testing.assert_allclose(res.params["w"][i], ref.params["w"], rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(res.history.loss[i], ref.history.loss, rtol=2e-5)
        assert res.rows[i]["finite"] is True
    # a grid point whose reward is NaN (sqrt of a negative parameter) is reported, not hidden
    bad = sweep(
        mdp,
        demos,
        horizon=T,
        reward_model=reward_fn,
        params={**start, "c": jnp.asarray(-1.0)},
        optimizer=opt,
        steps=STEPS,
    )
    assert bad.rows[0]["finite"] is False
    with pytest.raises(ValueError, match="needs initial params="):
        sweep(mdp, demos, horizon=T, reward_model=reward_fn, steps=STEPS)
    with pytest.raises(ValueError, match="with optimizer= give one value"):
        sweep(mdp, demos, horizon=T, optimizer=opt, learning_rate=[0.1, 0.2], steps=STEPS)
    with pytest.raises(ValueError, match="GradientTransformation"):
        sweep(mdp, demos, horizon=T, optimizer=optax.adam, steps=STEPS)


def test_an_equal_optimizer_built_anew_reuses_the_compiled_sweep(problem):
    """``optimizer=optax.sgd(0.1)`` written again finds the first sweep's programs (no trace, no
    compile), and its table equals the first's."""
    import optax
    from test_fit_recompile import compile_events

    mdp, demos, _ = problem
    first = sweep(mdp, demos, horizon=T, optimizer=optax.sgd(0.1), l2=[0.0, 0.5], steps=STEPS)
    with compile_events() as counts:
        again = sweep(mdp, demos, horizon=T, optimizer=optax.sgd(0.1), l2=[0.0, 0.5], steps=STEPS)
    assert not counts, f"the second sweep compiled: {dict(counts)}"
    assert again.rows == first.rows
