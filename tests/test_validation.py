"""Bad input: a ValueError at the Python boundary that names what is wrong and where."""

import re

import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax.envs.gridworld import gridworld


def _P(S=3, A=2):
    P = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            P[s, a, (s + a) % S] = 1.0
    return P


def test_transition_rows_must_sum_to_one():
    P = _P()
    P[1, 0, 1] = 0.5
    with pytest.raises(ValueError, match=r"state 1, action 0 sum to 0.5"):
        mj.TabularMDP(P, np.ones(3) / 3)


def test_negative_and_nan_probabilities():
    P = _P()
    P[2, 1, 0] = -0.1
    with pytest.raises(ValueError, match=r"negative probability .* state 2, action 1, next state 0"):
        mj.TabularMDP(P, np.ones(3) / 3)
    P = _P()
    P[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match=r"transitions has a non-finite value .* state 0, action 1, next state 2"):
        mj.TabularMDP(P, np.ones(3) / 3)
    with pytest.raises(ValueError, match=r"probabilities has a non-finite value .* state 0, action 0"):
        mj.SparseMDP(np.zeros((3, 2, 1), int), np.full((3, 2, 1), np.inf), np.ones(3) / 3)


def test_features_and_reward_must_be_finite():
    feats = np.zeros((3, 2))
    feats[1, 1] = np.inf
    with pytest.raises(ValueError, match=r"features has a non-finite value .* state 1, feature 1"):
        mj.TabularMDP(_P(), np.ones(3) / 3, features=feats)
    mdp = mj.TabularMDP(_P(), np.ones(3) / 3)
    with pytest.raises(ValueError, match=r"reward has a non-finite value .* state 2"):
        mj.soft_value_iteration(mdp, np.array([0.0, 1.0, np.nan]), horizon=3)


def test_shapes_that_disagree():
    with pytest.raises(ValueError, match=r"initial must have shape \[S\]"):
        mj.TabularMDP(_P(), np.ones(4) / 4)
    with pytest.raises(ValueError, match=r"transitions must have shape \[S, A, S\]"):
        mj.TabularMDP(np.ones((3, 2, 4)) / 4, np.ones(3) / 3)
    with pytest.raises(ValueError, match="features"):
        mj.TabularMDP(_P(), np.ones(3) / 3, features=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="probabilities must have the shape of successors"):
        mj.SparseMDP(np.zeros((3, 2, 1), int), np.ones((3, 2, 2)), np.ones(3) / 3)
    mdp = mj.TabularMDP(_P(), np.ones(3) / 3)
    with pytest.raises(ValueError, match=r"reward must have shape \[S\]"):
        mj.soft_value_iteration(mdp, np.zeros(5), horizon=3)


def test_initial_distribution_must_sum_to_one():
    with pytest.raises(ValueError, match="initial must sum to 1, sums to 0.9"):
        mj.TabularMDP(_P(), np.array([0.3, 0.3, 0.3]))
    with pytest.raises(ValueError, match="initial has a negative probability"):
        mj.TabularMDP(_P(), np.array([1.2, -0.2, 0.0]))


def test_successor_out_of_range_is_not_clamped():
    succ = np.zeros((3, 2, 1), int)
    succ[2, 1, 0] = 3
    with pytest.raises(ValueError, match=r"successors\[2, 1, 0\] = 3 is out of range"):
        mj.SparseMDP(succ, np.ones((3, 2, 1)), np.ones(3) / 3)


def test_state_without_actions_is_a_dead_end():
    # No longer an error: a dead end gets policy 0 and log-value NEG before the horizon (its
    # semantics are tested in tests/test_goals.py).
    mdp = mj.TabularMDP(_P(), np.ones(3) / 3, action_mask=np.array([[1, 1], [0, 0], [1, 0]], bool))
    sv = mj.soft_value_iteration(mdp, np.zeros(3), horizon=2)
    assert np.all(np.asarray(sv.policy[:, 1]) == 0) and float(sv.v[0, 1]) < -1e20


def test_demonstration_errors_name_trajectory_and_step():
    mdp = mj.TabularMDP(
        _P(),
        np.ones(3) / 3,
        action_mask=np.array([[1, 1], [1, 1], [1, 0]], bool),
        terminal=np.array([False, False, False]),
    )
    good = mj.Demonstrations([[0, 1, 2]], [[1, 1]])
    mj.log_likelihood(mdp, np.zeros(3), good, horizon=2)
    cases = [
        (([[0, 1, 2], [0, 5, 1]], [[1, 1], [0, 0]]), "trajectory 1, step 1: state 5 is out of range"),
        (([[0, 1, 2], [0, 1, 2]], [[1, 1], [1, 7]]), "trajectory 1, step 1: action 7 is out of range"),
        (([[0, 1, 1]], [[0, 0]]), "trajectory 0, step 0: the dynamics give probability 0 to 0 --(action 0)--> 1"),
        (([[0, 2, 0]], [[0, 1]]), None),
        (([[1, 2, 2]], [[1, 1]]), "trajectory 0, step 1: action 1 is not available in state 2"),
    ]
    for (states, actions), message in cases:
        demos = mj.Demonstrations(states, actions)
        if message is None:
            with pytest.raises(ValueError):
                mj.log_likelihood(mdp, np.zeros(3), demos, horizon=2)
            continue
        with pytest.raises(ValueError, match=re.escape(message)):
            mj.log_likelihood(mdp, np.zeros(3), demos, horizon=2)
    with pytest.raises(ValueError, match="trajectory 0 has 2 steps, more than the horizon 1"):
        mj.log_likelihood(mdp, np.zeros(3), good, horizon=1)


def test_trajectory_continuing_after_terminal_state():
    mdp = mj.TabularMDP(_P(), np.ones(3) / 3, terminal=np.array([False, True, False]))
    demos = mj.Demonstrations([[0, 1, 2]], [[1, 1]])
    with pytest.raises(ValueError, match="trajectory 0, step 1: state 1 is terminal but the trajectory goes on"):
        mj.log_likelihood(mdp, np.zeros(3), demos, horizon=2)


def test_demonstration_construction_errors():
    with pytest.raises(ValueError, match="trajectory 1 has 2 states and 2 actions"):
        mj.Demonstrations([[0, 1], [0, 1]], [[0], [0, 1]])
    with pytest.raises(ValueError, match="empty"):
        mj.Demonstrations([], [])
    with pytest.raises(ValueError, match=r"states \(2, 3\) and actions \(2, 3\) disagree"):
        mj.Demonstrations(np.zeros((2, 3), int), np.zeros((2, 3), int))
    with pytest.raises(ValueError, match="trajectory 1: length 4 is outside"):
        mj.Demonstrations(np.zeros((2, 3), int), np.zeros((2, 2), int), lengths=[1, 4])
    with pytest.raises(ValueError, match="must hold integers"):
        mj.Demonstrations(np.zeros((1, 3)) + 0.5, np.zeros((1, 2), int))


def test_options_are_checked():
    mdp = gridworld(3)
    r = jnp.zeros(9)
    with pytest.raises(ValueError, match="method must be one of"):
        mj.soft_value_iteration(mdp, r, horizon=3, method="bellman")
    with pytest.raises(ValueError, match="boundary must be one of"):
        mj.soft_value_iteration(mdp, r, horizon=3, boundary="open")
    with pytest.raises(ValueError, match="needs discount < 1"):
        mj.soft_value_iteration(mdp, r, horizon=None)
    with pytest.raises(ValueError, match="horizon must be a positive int"):
        mj.soft_value_iteration(mdp, r, horizon=0)
    with pytest.raises(ValueError, match=r"discount must lie in \[0, 1\]"):
        mj.soft_value_iteration(mdp, r, horizon=3, discount=1.5)


def test_edges_out_of_range():
    with pytest.raises(ValueError, match="edge 1: dst = 9 is out of range"):
        mj.SparseMDP.from_edges([0, 1], [1, 9], num_states=3, terminal=[False, False, True])


# --------------------------------------------------------------------------------------------
# Inputs that would give a silently wrong answer without a check.


@pytest.fixture(scope="module")
def fit_problem():
    """A 3x3 slippery grid world with 3 features, 6 demonstrations of 4 steps."""
    import jax

    mdp = gridworld(3, slip=0.1, features=np.eye(9)[:, :3])
    sv = mj.soft_value_iteration(mdp, mdp.features @ jnp.array([1.0, 0.0, -1.0]), horizon=4)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, sv.policy, num_trajectories=6)
    return mdp, sv.policy, demos


GOAL = r'boundary="goal" needs a goal state: the MDP has no terminal state'


def test_goal_boundary_without_any_goal_state_raises(fit_problem):
    mdp, _, demos = fit_problem
    r = jnp.zeros(9)
    with pytest.raises(ValueError, match=GOAL):
        mj.soft_value_iteration(mdp, r, horizon=4, boundary="goal")
    with pytest.raises(ValueError, match=GOAL):
        mj.value_iteration(mdp, r, horizon=4, boundary="goal")
    with pytest.raises(ValueError, match=GOAL):
        mj.log_likelihood(mdp, r, demos, horizon=4, boundary="goal")
    with pytest.raises(ValueError, match=GOAL):
        mj.fit(mdp, demos, horizon=4, boundary="goal", steps=2)
    from maxent_jax.sweep import sweep

    with pytest.raises(ValueError, match=GOAL):  # vmapped fits: checked before compiling
        sweep(mdp, demos, horizon=4, boundary="goal", steps=2)
    with pytest.raises(ValueError, match=GOAL):  # a terminal mask with no True is no goal either
        mj.soft_value_iteration(mdp.replace(terminal=jnp.zeros(9, bool)), r, horizon=4, boundary="goal")
    # With a goal state the values are finite where the goal is reachable, and a goal given by
    # the caller (goal-conditioned passes) satisfies the helper.
    goal_mdp = gridworld(3, slip=0.0).replace(terminal=jnp.arange(9) == 8)
    v = mj.soft_value_iteration(goal_mdp, r, horizon=4, boundary="goal").v[0]
    assert np.all(np.asarray(v) > -1e3)
    mj.planning.check_goal_boundary(mdp, "goal", goal=8)
    mj.planning.check_goal_boundary(mdp, "fixed")


def test_fit_rejects_non_finite_features_and_initial_params(fit_problem):
    mdp, _, demos = fit_problem
    f = np.asarray(mdp.features).copy()
    f[2, 1] = np.nan
    # replace() does not re-validate (it must work on tracers): fit checks at its boundary.
    with pytest.raises(ValueError, match=r"mdp.features has a non-finite value \(nan\) at state 2, feature 1"):
        mj.fit(mdp.replace(features=jnp.asarray(f)), demos, horizon=4, steps=2)
    with pytest.raises(ValueError, match=r"params has a non-finite value \(nan\) at index 1"):
        mj.fit(mdp, demos, horizon=4, params=jnp.array([0.0, np.nan, 0.0]), steps=2)
    with pytest.raises(ValueError, match=r"params has a non-finite value \(inf\) at index 2"):
        mj.fit(mdp, demos, horizon=4, params=np.array([0.0, 0.0, np.inf]), steps=2)
    import jax

    with pytest.raises(ValueError, match=r"features has a non-finite value \(nan\) at state 2, feature 1"):
        mj.feature_expectations(mdp, fit_problem[1], features=f)
    mlp = mj.mlp_reward((4,))
    p = mlp.init(jax.random.PRNGKey(0), mdp.features)
    p[0] = (p[0][0].at[1, 2].set(-np.inf), p[0][1])
    with pytest.raises(ValueError, match=r"params\[0\]\[0\] has a non-finite value \(-inf\) at index 1, index 2"):
        mj.fit(mdp, demos, horizon=4, reward_model=mlp, params=p, steps=2)


@pytest.mark.parametrize("case", ["double", "negative", "masked", "stationary"])
def test_visitation_rejects_policies_that_are_not_distributions(fit_problem, case):
    mdp, policy, _ = fit_problem
    policy = np.asarray(policy, np.float64)
    if case == "double":
        bad, match = policy * 2, r"policy rows must sum to 1 .* row at time 0, state 0 sums to 2"
        calls = [mj.state_visitation, mj.state_action_visitation, mj.feature_expectations]
    elif case == "negative":
        bad = policy.copy()
        bad[2, 5] = [1.2, -0.1, -0.05, -0.05]
        match = r"negative probability \(-0.1\) at time 2, state 5, action 1"
        calls = [mj.state_visitation, mj.state_action_visitation]
    elif case == "masked":
        mask = np.ones((9, 4), bool)
        mask[4, 3] = False
        mdp = mdp.replace(action_mask=jnp.asarray(mask))
        bad = policy.copy()
        bad[:, 4] = [0.5, 0.25, 0.25, 0.0]
        mj.state_visitation(mdp, jnp.asarray(bad))  # no mass on the masked action: accepted
        bad[1, 4] = [0.25, 0.25, 0.25, 0.25]
        match = r"probability 0.25 on a masked action at time 1, state 4, action 3"
        calls = [mj.state_visitation]
    else:
        bad = policy[0].copy()
        bad[7] *= 0.5
        match = r"row at state 7 sums to 0.5"
        calls = [
            lambda m, p: mj.discounted_occupancy(m, p, discount=0.9),
            lambda m, p: mj.discounted_state_action_occupancy(m, p, discount=0.9),
            lambda m, p: mj.feature_expectations(m, p, discount=0.9),
        ]
    for call in calls:
        with pytest.raises(ValueError, match=match):
            call(mdp, jnp.asarray(bad))


def test_policy_rows_at_terminal_states_are_not_read_nor_checked(fit_problem):
    mdp, policy, _ = fit_problem
    mdp = mdp.replace(terminal=jnp.arange(9) == 8)
    policy = np.asarray(policy).copy()
    policy[:, 8] = 0.0  # the forward pass makes no decision there
    d = mj.state_visitation(mdp, jnp.asarray(policy))
    policy[:, 8] = 0.25
    np.testing.assert_allclose(d, mj.state_visitation(mdp, jnp.asarray(policy)))
    np.testing.assert_allclose(np.asarray(d).sum(-1), 1.0, atol=1e-5)


def test_fit_rejects_params_of_the_wrong_shape(fit_problem):
    import jax

    mdp, _, demos = fit_problem
    with pytest.raises(
        ValueError,
        match=r"params of linear_reward\(\) must have shape \[K\] = \(3,\) "
        r"for features of shape \(9, 3\), got \(4,\)",
    ):
        mj.fit(mdp, demos, horizon=4, params=jnp.zeros(4), steps=2)
    with pytest.raises(ValueError, match=r"params of linear_reward\(\) must have shape \[K\]"):
        mj.fit(mdp, demos, horizon=4, params=jnp.zeros((3, 1)), steps=2)
    mlp = mj.mlp_reward((4,))
    p = mlp.init(jax.random.PRNGKey(0), jnp.zeros((9, 5)))  # built for 5 features, not 3
    with pytest.raises(ValueError, match=r"do not fit the reward model on features of shape \(9, 3\)"):
        mj.fit(mdp, demos, horizon=4, reward_model=mlp, params=p, steps=2)
    with pytest.raises(ValueError, match=r"must give \[S\] = \(9,\) or \[S, A\] = \(9, 4\)"):
        mj.fit(
            mdp, demos, horizon=4, reward_model=lambda p, f: f @ p[:, None] * jnp.ones(2), params=jnp.zeros(3), steps=2
        )


@pytest.mark.parametrize("x64_on", [False, True])
def test_integer_features_and_params_are_cast_to_the_float_dtype(fit_problem, x64_on):
    import jax

    mdp, _, demos = fit_problem
    with jax.enable_x64(x64_on):
        want = jnp.float64 if x64_on else jnp.float32
        int_f = jnp.asarray(np.eye(9, dtype=np.int32)[:, :3])
        p0 = mj.linear_reward().init(jax.random.PRNGKey(0), int_f)
        assert p0.dtype == want
        r = mj.linear_reward().apply(jnp.ones(3, want), int_f)
        assert r.dtype == want
        mdp_f = mdp.replace(features=jnp.asarray(mdp.features, want))
        mdp_i = mdp.replace(features=int_f)
        ref = mj.fit(mdp_f, demos, horizon=4, steps=5)
        for m, params in ((mdp_i, None), (mdp_f, jnp.zeros(3, jnp.int32)), (mdp_i, [0, 0, 0])):
            res = mj.fit(m, demos, horizon=4, steps=5, params=params)
            assert res.params.dtype == want
            # the cast happens at the boundary: the same program on the same values, bit for bit
            np.testing.assert_array_equal(res.params, ref.params)
        grad = jax.grad(lambda p: mj.log_likelihood(mdp, mj.linear_reward().apply(p, int_f), demos, horizon=4))(p0)
        assert np.all(np.isfinite(grad)) and np.any(np.asarray(grad) != 0)


def test_fit_that_becomes_non_finite_names_the_step_or_flags_it_under_jit(fit_problem):
    import jax
    import optax

    mdp, _, demos = fit_problem
    opts = dict(horizon=4, steps=6, optimizer=optax.sgd(1e38))
    with pytest.raises(ValueError, match=r"became non-finite at step (\d+) \(loss") as err:
        mj.fit(mdp, demos, **opts)
    step = int(re.search(r"at step (\d+)", str(err.value)).group(1))
    # Under jit nothing can raise: History.finite marks the same step.
    finite = jax.jit(lambda m: mj.fit(m, demos, **opts).history.finite)(mdp)
    assert finite.shape == (6,) and finite.dtype == bool
    assert int(np.argmin(np.asarray(finite))) == step and not bool(finite[step])
    assert np.all(np.asarray(finite)[:step])
    # An ordinary fit is finite at every step.
    assert bool(np.all(mj.fit(mdp, demos, horizon=4, steps=6).history.finite))
