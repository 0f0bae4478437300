"""Property tests (hypothesis) over random MDPs, and a fuzz of the input validation.

* visitation is a probability distribution at every t; policy rows sum to 1 over valid actions;
  the log-likelihood of any valid demonstrations is <= 0; its gradient is finite;
* random malformed inputs always raise ValueError (never another exception, a crash or a NaN);
* float32 agrees with float64.

Shapes are drawn from a small set so that jit compiles a bounded number of programs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import maxent_jax as mj
import reference as ref
from conftest import random_dense

SETTINGS = settings(
    max_examples=10,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
T = 3


@st.composite
def mdp_cases(draw, *, allow_terminal=True, allow_sparse=True):
    """(mdp, reward [S, A], arrays): S = 4, A = 3, with masks and terminal states always given as
    arrays (all valid / none terminal when not drawn), so every case shares a few pytree shapes."""
    S, A = 4, 3
    seed = draw(st.integers(0, 2**31 - 1))
    masked = draw(st.booleans())
    terminal = allow_terminal and draw(st.booleans())
    sparse = allow_sparse and draw(st.booleans())
    rng = np.random.default_rng(seed)
    k = 2 if sparse else draw(st.sampled_from([None, 2]))
    arrays = random_dense(rng, S, A, num_successors=k, masked=masked, terminal=terminal)
    if arrays["action_mask"] is None:
        arrays["action_mask"] = np.ones((S, A), bool)
    if arrays["terminal"] is None:
        arrays["terminal"] = np.zeros(S, bool)
    scale = draw(st.sampled_from([0.1, 1.0, 30.0]))  # large rewards: stability
    reward = rng.normal(size=(S, A)) * scale
    mdp = mj.TabularMDP(**arrays)
    if sparse:
        mdp = mj.SparseMDP.from_dense(mdp)
    return mdp, reward, arrays


def _walk(rng, arrays, n=6):
    """Valid demonstrations drawn in NumPy: uniform valid actions, stop at terminal states."""
    P, mask, term, init = (np.asarray(arrays[k]) for k in ("transitions", "action_mask", "terminal", "initial"))
    S = P.shape[0]
    states = np.zeros((n, T + 1), int)
    actions = np.zeros((n, T), int)
    lengths = np.full(n, T)
    for i in range(n):
        s = rng.choice(S, p=init / init.sum())
        states[i] = s
        for t in range(T):
            if term[s]:
                lengths[i] = t
                break
            a = rng.choice(np.flatnonzero(mask[s]))
            s = rng.choice(S, p=P[s, a] / P[s, a].sum())
            actions[i, t] = a
            states[i, t + 1 :] = s
    return states, actions, lengths


def _valid(mdp):
    mask = np.asarray(mdp.mask)
    term = np.asarray(mdp.terminal_mask)
    return mask, term


@SETTINGS
@given(case=mdp_cases(), method=st.sampled_from(["causal", "ziebart2008"]), boundary=st.sampled_from(["fixed", "goal"]))
def test_policy_and_visitation_are_distributions(case, method, boundary):
    mdp, reward, _ = case
    if boundary == "goal" and not np.asarray(mdp.terminal_mask).any():
        with pytest.raises(ValueError, match="needs a goal state"):
            mj.soft_value_iteration(mdp, reward, horizon=T, method=method, boundary=boundary)
        return
    sv = mj.soft_value_iteration(mdp, reward, horizon=T, method=method, boundary=boundary)
    pi = np.asarray(sv.policy, dtype=np.float64)
    assert pi.shape == (T, mdp.num_states, mdp.num_actions)
    assert np.all(np.isfinite(pi)) and np.all(pi >= 0)
    assert np.all(np.isfinite(np.asarray(sv.v))) and np.all(np.isfinite(np.asarray(sv.q)))
    mask, term = _valid(mdp)
    live = ~term
    np.testing.assert_allclose(pi[:, live].sum(-1), 1.0, atol=1e-5)
    assert np.all(pi[:, ~mask & live[:, None]] < 1e-6)  # masked actions are never taken
    d = np.asarray(mj.state_visitation(mdp, sv.policy), dtype=np.float64)
    assert d.shape == (T + 1, mdp.num_states)
    assert np.all(d >= -1e-7)
    np.testing.assert_allclose(d.sum(1), 1.0, atol=1e-5)  # a distribution at every t
    np.testing.assert_allclose(d[0], np.asarray(mdp.initial), atol=1e-6)
    dsa = np.asarray(mj.state_action_visitation(mdp, sv.policy), dtype=np.float64)
    # decisions are taken exactly where the mass is not terminal
    np.testing.assert_allclose(dsa.sum(-1), d[:T] * live, atol=1e-5)


@SETTINGS
@given(case=mdp_cases(allow_terminal=False), discount=st.sampled_from([0.5, 0.9]))
def test_infinite_horizon_policy_rows_sum_to_one(case, discount):
    mdp, reward, _ = case
    sv = mj.soft_value_iteration(mdp, reward / 30.0, horizon=None, discount=discount)
    pi = np.asarray(sv.policy, dtype=np.float64)
    assert pi.shape == (mdp.num_states, mdp.num_actions)
    np.testing.assert_allclose(pi.sum(-1), 1.0, atol=1e-5)
    occ = np.asarray(mj.discounted_occupancy(mdp, sv.policy, discount=discount))
    assert np.all(occ >= -1e-6)
    np.testing.assert_allclose(occ.sum(), 1.0 / (1.0 - discount), rtol=1e-4)


@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(case=mdp_cases(), discount=st.floats(0.5, 0.995), tol=st.sampled_from([1e-6, 1e-9]))
def test_infinite_horizon_error_is_within_tol(case, discount, tol):
    """|V - V*|∞ <= tol (float64) against a dense linear solve at the converged policy, for soft and
    hard values; the discounted occupancy within tol in the 1-norm."""
    mdp, reward, arrays = case
    P, term = arrays["transitions"], arrays["terminal"]
    with jax.enable_x64(True):
        # rebuilt under x64: the drawn MDP holds float32 dynamics
        sparse = isinstance(mdp, mj.SparseMDP)
        mdp = mj.TabularMDP(**arrays)
        mdp = mj.SparseMDP.from_dense(mdp) if sparse else mdp
        sv = mj.soft_value_iteration(mdp, reward, horizon=None, discount=discount, tol=tol)
        assert bool(sv.converged)
        pi = np.asarray(sv.policy)
        v_star = ref.soft_policy_values(P, reward, discount, pi, terminal=term)
        assert np.abs(np.asarray(sv.v) - v_star).max() <= tol
        hard = mj.value_iteration(mdp, reward, horizon=None, discount=discount, tol=tol)
        pg = np.asarray(hard.policy)
        v_hard = ref.soft_policy_values(P, np.where(pg > 0, reward, 0.0), discount, pg, terminal=term)
        assert np.abs(np.asarray(hard.v) - v_hard).max() <= tol
        if not term.any():
            d = np.asarray(mj.discounted_occupancy(mdp, sv.policy, discount=discount, tol=tol))
            d_star = ref.discounted_occupancy(P, pi, arrays["initial"], discount)
            assert np.abs(d - d_star).sum() <= tol


@SETTINGS
@given(case=mdp_cases(), seed=st.integers(0, 1000), method=st.sampled_from(["causal", "ziebart2008"]))
def test_log_likelihood_is_nonpositive_and_its_gradient_finite(case, seed, method):
    mdp, reward, arrays = case
    demos = mj.Demonstrations(*_walk(np.random.default_rng(seed), arrays))
    ll, grad = jax.value_and_grad(lambda r: mj.log_likelihood(mdp, r, demos, horizon=T, method=method))(
        jnp.asarray(reward, jnp.float32)
    )
    assert np.isfinite(float(ll)) and float(ll) <= 1e-6
    assert np.all(np.isfinite(np.asarray(grad)))
    per = np.asarray(mj.trajectory_log_probs(mdp, reward, demos, horizon=T, method=method))
    assert np.all(per <= 1e-6)


# ----------------------------------------------------------------------------------------------
# float32 against float64


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(case=mdp_cases(allow_sparse=False), method=st.sampled_from(["causal", "ziebart2008"]))
def test_float32_agrees_with_float64(case, method):
    _, reward, arrays = case
    reward = reward / 30.0  # moderate rewards: float32 rounding stays ~1e-6 relative

    demo_arrays = _walk(np.random.default_rng(0), arrays, n=5)

    def compute():
        mdp = mj.TabularMDP(**arrays)
        sv = mj.soft_value_iteration(mdp, reward, horizon=T, method=method)
        d = mj.state_visitation(mdp, sv.policy)
        ll = mj.log_likelihood(mdp, reward, mj.Demonstrations(*demo_arrays), horizon=T, method=method)
        return sv.policy, sv.v, d, ll

    p32, v32, d32, ll32 = compute()
    assert p32.dtype == jnp.float32
    with jax.enable_x64(True):
        p64, v64, d64, ll64 = compute()
        assert p64.dtype == jnp.float64
        finite = np.asarray(v64) > -1e20  # unreachable-goal values are a large finite negative
        # float32 is the point here, so the tolerances come from the computation: each of the T
        # backups rounds a logsumexp over A actions and a dense expectation over S successors,
        # a relative error of ~(A + S + 2) eps of max(1, |V|); later backups carry it as weighted
        # averages (no growth), so |dV| <= T (A + S + 2) eps max(1, |V|), times 4 for the
        # rounding of the inputs and of exp / log themselves. pi = exp(Q - V) and log pi err by
        # 2 |dV|; the visitation's L1 error grows by A |d pi| + (S + A) eps per step; the
        # log-likelihood sums at most T log pi terms.
        S, A = np.shape(arrays["transitions"])[:2]
        eps = float(np.finfo(np.float32).eps)
        dv = 4 * T * (A + S + 2) * eps * max(1.0, float(np.abs(np.asarray(v64)[finite]).max()))
        np.testing.assert_allclose(np.asarray(p32), np.asarray(p64), rtol=0, atol=2 * dv)
        np.testing.assert_allclose(np.asarray(d32), np.asarray(d64), rtol=0, atol=T * (A * 2 * dv + (S + A) * eps))
        np.testing.assert_allclose(np.asarray(v32)[finite], np.asarray(v64)[finite], rtol=0, atol=dv)
        np.testing.assert_allclose(float(ll32), float(ll64), rtol=0, atol=T * 2 * dv)


# ----------------------------------------------------------------------------------------------
# fuzz of the input validation

MDP_CORRUPTIONS = [
    "nan_transition",
    "negative_transition",
    "row_sum",
    "inf_transition",
    "initial_shape",
    "initial_sum",
    "initial_negative",
    "features_nan",
    "features_rows",
    "features_rank",
    "terminal_shape",
    "mask_shape",
    "transitions_rank",
    "transitions_square",
    "ragged",
]


def _corrupt_mdp(arrays, kind, rng):
    a = {k: (None if v is None else np.array(v)) for k, v in arrays.items()}
    P = a["transitions"]
    S, A, _ = P.shape
    s, act = rng.integers(S), rng.integers(A)
    if a["action_mask"] is not None:
        # corrupt a valid action's row (masked rows may legitimately be anything)
        valid = np.argwhere(a["action_mask"])
        s, act = valid[rng.integers(len(valid))]
    if kind == "nan_transition":
        P[s, act, rng.integers(S)] = np.nan
    elif kind == "inf_transition":
        P[s, act, rng.integers(S)] = np.inf
    elif kind == "negative_transition":
        j, k = rng.choice(S, size=2, replace=False)
        P[s, act] = 0.0
        P[s, act, j], P[s, act, k] = 1.5, -0.5  # sums to 1, one entry < 0
    elif kind == "row_sum":
        P[s, act] *= rng.choice([0.5, 1.5, 0.0, 3.0])
    elif kind == "initial_shape":
        a["initial"] = np.full(S + 1, 1.0 / (S + 1))
    elif kind == "initial_sum":
        a["initial"] = a["initial"] * rng.choice([0.5, 2.0])
    elif kind == "initial_negative":
        init = np.zeros(S)
        init[0], init[1] = 1.5, -0.5
        a["initial"] = init
    elif kind == "features_nan":
        a["features"][rng.integers(S), 0] = np.nan
    elif kind == "features_rows":
        a["features"] = np.zeros((S + 2, 3))
    elif kind == "features_rank":
        a["features"] = np.zeros((S, A, 2, 2))
    elif kind == "terminal_shape":
        a["terminal"] = np.zeros(S + 1, bool)
    elif kind == "mask_shape":
        a["action_mask"] = np.ones((S, A + 1), bool)
    elif kind == "transitions_rank":
        a["transitions"] = P[:, :, 0]
    elif kind == "transitions_square":
        a["transitions"] = P[:, :, :-1]
    elif kind == "ragged":
        a["transitions"] = [[list(row) for row in P[0]], [list(P[1, 0])]]
    return a


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(case=mdp_cases(), kind=st.sampled_from(MDP_CORRUPTIONS), seed=st.integers(0, 10**6), sparse=st.booleans())
def test_malformed_mdps_raise_value_error(case, kind, seed, sparse):
    _, _, arrays = case
    bad = _corrupt_mdp(arrays, kind, np.random.default_rng(seed))
    with pytest.raises(ValueError):
        mdp = mj.TabularMDP(**bad)
        if sparse:
            mj.SparseMDP.from_dense(mdp)


DEMO_CORRUPTIONS = [
    "state_range",
    "negative_state",
    "action_range",
    "length_negative",
    "length_beyond_T",
    "impossible_step",
    "masked_action",
    "shape_mismatch",
    "after_terminal",
    "float_states",
    "empty",
]


@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(case=mdp_cases(), kind=st.sampled_from(DEMO_CORRUPTIONS), seed=st.integers(0, 10**6))
def test_malformed_demonstrations_raise_value_error(case, kind, seed):
    mdp, reward, arrays = case
    rng = np.random.default_rng(seed)
    S, A = mdp.num_states, mdp.num_actions
    states, actions, lengths = _walk(rng, arrays, n=4)
    mj.Demonstrations(states, actions, lengths).validate(mdp, horizon=T)  # valid before
    i = rng.integers(4)
    live = np.flatnonzero(lengths > 0)
    P = np.asarray(mdp.to_dense().transitions if hasattr(mdp, "to_dense") else mdp.transitions)
    mask, term = _valid(mdp)
    if kind in ("state_range", "negative_state", "action_range", "impossible_step", "masked_action"):
        assume(live.size > 0)
        i = live[rng.integers(live.size)]
    if kind == "state_range":
        states[i, rng.integers(lengths[i] + 1)] = S + rng.integers(3)
    elif kind == "negative_state":
        states[i, 0] = -1
    elif kind == "action_range":
        actions[i, rng.integers(lengths[i])] = A + rng.integers(3)
    elif kind == "length_negative":
        lengths[i] = -1
    elif kind == "length_beyond_T":
        lengths[i] = T + 1
    elif kind == "impossible_step":
        t = rng.integers(lengths[i])
        impossible = np.flatnonzero(P[states[i, t], actions[i, t]] <= 0)
        assume(impossible.size > 0)
        states[i, t + 1] = impossible[0]
    elif kind == "masked_action":
        t = rng.integers(lengths[i])
        banned = np.flatnonzero(~mask[states[i, t]])
        assume(banned.size > 0)
        actions[i, t] = banned[0]
    elif kind == "shape_mismatch":
        actions = actions[:, :-1]
    elif kind == "after_terminal":
        assume(term.any())
        states[i, 0] = np.flatnonzero(term)[0]
        lengths[i] = max(lengths[i], 1)
    elif kind == "float_states":
        states = states + 0.5
    elif kind == "empty":
        states, actions, lengths = states[:0], actions[:0], lengths[:0]
    with pytest.raises(ValueError):
        d = mj.Demonstrations(states, actions, lengths)
        d.validate(mdp, horizon=T)  # what log_likelihood and fit run before compiling
    with pytest.raises(ValueError):
        mj.log_likelihood(mdp, reward, mj.Demonstrations(states, actions, lengths), horizon=T)


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=mdp_cases(),
    which=st.sampled_from(
        [
            "reward_shape",
            "reward_nan",
            "horizon_zero",
            "horizon_bool",
            "horizon_float",
            "discount_big",
            "discount_nan",
            "method",
            "boundary",
            "infinite_undiscounted",
            "goal_infinite",
            "policy_shape",
        ]
    ),
)
def test_malformed_call_arguments_raise_value_error(case, which):
    mdp, reward, _ = case
    S, A = mdp.num_states, mdp.num_actions
    kw = dict(horizon=T)
    r = reward
    if which == "reward_shape":
        r = np.zeros((S + 1,))
    elif which == "reward_nan":
        r = reward.copy()
        r[0, 0] = np.nan
    elif which == "horizon_zero":
        kw["horizon"] = 0
    elif which == "horizon_bool":
        kw["horizon"] = True
    elif which == "horizon_float":
        kw["horizon"] = 2.5
    elif which == "discount_big":
        kw["discount"] = 1.5
    elif which == "discount_nan":
        kw["discount"] = float("nan")
    elif which == "method":
        kw["method"] = "bogus"
    elif which == "boundary":
        kw["boundary"] = "bogus"
    elif which == "infinite_undiscounted":
        kw["horizon"] = None
    elif which == "goal_infinite":
        kw.update(horizon=None, discount=0.9, boundary="goal")
    if which == "policy_shape":
        with pytest.raises(ValueError):
            mj.state_visitation(mdp, np.full((T, S, A + 1), 1.0 / (A + 1)))
        return
    with pytest.raises(ValueError):
        mj.soft_value_iteration(mdp, r, **kw)


# --------------------------------------------------------------------------------------------
# Fuzz of the input checks: malformed policies, features and parameters.

POLICY_CORRUPTIONS = ("scale", "negative", "masked", "nan", "zero_row")


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(case=mdp_cases(), kind=st.sampled_from(POLICY_CORRUPTIONS), seed=st.integers(0, 10**6), stationary=st.booleans())
def test_malformed_policies_raise_value_error(case, kind, seed, stationary):
    """A corrupted row at a random non-terminal state raises ValueError in every visitation
    function; the uncorrupted policy is accepted."""
    mdp, reward, arrays = case
    rng = np.random.default_rng(seed)
    mask, term = np.asarray(arrays["action_mask"]), np.asarray(arrays["terminal"])
    live = np.flatnonzero(~term)
    assume(live.size > 0)
    pi = np.asarray(mj.soft_value_iteration(mdp, reward / 30.0, horizon=T).policy, np.float64)
    if stationary:
        pi = pi[0]
    t = int(rng.integers(T))
    s = int(rng.choice(live))
    row = (s,) if stationary else (t, s)
    bad = pi.copy()
    if kind == "scale":
        bad[row] *= rng.choice([0.0, 0.5, 1.5, 3.0])
    elif kind == "negative":
        a = int(rng.choice(np.flatnonzero(mask[s])))
        bad[row + (a,)] = -rng.uniform(1e-3, 1.0)
    elif kind == "masked":
        assume((~mask[s]).any())
        bad[row + (int(rng.choice(np.flatnonzero(~mask[s]))),)] += 0.1
        bad[row] /= bad[row].sum()  # still sums to 1: only the masked mass is wrong
    elif kind == "nan":
        bad[row + (int(rng.integers(mdp.num_actions)),)] = rng.choice([np.nan, np.inf])
    else:
        bad[row] = 0.0
    if stationary:
        calls = [
            lambda p: mj.discounted_occupancy(mdp, p, discount=0.9),
            lambda p: mj.discounted_state_action_occupancy(mdp, p, discount=0.9),
        ]
    else:
        calls = [lambda p: mj.state_visitation(mdp, p), lambda p: mj.state_action_visitation(mdp, p)]
    for call in calls:
        call(jnp.asarray(pi))  # the solver's own policy is accepted
        with pytest.raises(ValueError, match="policy"):
            call(jnp.asarray(bad))


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=mdp_cases(allow_sparse=False),
    which=st.sampled_from(["feature_nan", "feature_inf", "param_nan", "param_inf", "param_shape", "param_rank"]),
    seed=st.integers(0, 10**6),
)
def test_malformed_features_and_params_raise_value_error_in_fit(case, which, seed):
    """fit raises ValueError naming the features or params, before compiling anything."""
    mdp, _, arrays = case
    rng = np.random.default_rng(seed)
    S, K = mdp.num_states, 3
    feats = rng.normal(size=(S, K))
    params = np.zeros(K)
    if which.startswith("feature"):
        feats[int(rng.integers(S)), int(rng.integers(K))] = np.nan if which == "feature_nan" else -np.inf
    elif which in ("param_nan", "param_inf"):
        params[int(rng.integers(K))] = np.nan if which == "param_nan" else np.inf
    elif which == "param_shape":
        params = np.zeros(K + int(rng.integers(1, 3)))
    else:
        params = np.zeros((K, 1))
    states, actions, lengths = _walk(rng, arrays)
    demos = mj.Demonstrations(states, actions, lengths)
    m = mdp.replace(features=jnp.asarray(feats, mdp.initial.dtype))  # replace() does not validate
    with pytest.raises(ValueError, match="features" if which.startswith("feature") else "params"):
        mj.fit(m, demos, horizon=T, params=jnp.asarray(params), steps=1)
