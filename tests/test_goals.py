"""Per-trajectory destinations (``Demonstrations(goals=)``, ``goal=``), dead ends, and the
rematerialised backward scan, against exhaustive path enumeration on tiny deterministic graphs.

The tests that compare two paths of one computation (a goal batch vs one goal at a time, chunked
vs whole, rematerialised vs stored) and the enumerations run in float64 (the ``x64`` fixture) at
1e-10: the paths differ only in reduction order, ~1e-16 relative on any CPU."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax import _validation as V

# A deterministic graph with a dead end (state 5: no action), an absorbing non-goal state
# (state 4: terminal in the MDP), and a state (6) from which only itself, the dead end and 4 are
# reachable.
S, A = 7, 3
SUCC = np.array([[1, 2, 3], [2, 3, 0], [3, 5, 1], [3, 0, 4], [4, 4, 4], [5, 5, 5], [5, 4, 6]])
MASK = np.array([[1, 1, 1], [1, 1, 0], [1, 1, 1], [0, 1, 1], [1, 1, 1], [0, 0, 0], [1, 1, 1]], bool)
TERMINAL = np.zeros(S, bool)
TERMINAL[4] = True
RNG = np.random.default_rng(3)
R = -np.abs(RNG.normal(size=(S, A))) - 0.1


def sparse():
    return mj.SparseMDP(SUCC[..., None], np.ones((S, A, 1)), np.full(S, 1 / S), action_mask=MASK, terminal=TERMINAL)


def dense():
    P = np.zeros((S, A, S))
    P[np.arange(S)[:, None], np.arange(A)[None], SUCC] = 1.0
    return mj.TabularMDP(P, np.full(S, 1 / S), action_mask=MASK, terminal=TERMINAL)


def enumerate_log_z(r, s0, goal, T, boundary):
    """log Σ exp(return) over the paths from s0 the model allows toward ``goal``, by brute force.

    The goal absorbs (the path ends there); other terminal states absorb as non-goals; a dead end
    cannot be left. boundary="goal": a path counts if it is at the goal by step T;
    "fixed": any path that lasts T steps or is absorbed earlier.
    """
    returns = []

    def extend(s, t, ret):
        if s == goal:
            returns.append(ret)
            return
        if TERMINAL[s]:
            if boundary == "fixed":
                returns.append(ret)
            return
        if t == T:
            if boundary == "fixed":
                returns.append(ret)
            return
        for a in range(A):
            if MASK[s, a]:
                extend(int(SUCC[s, a]), t + 1, ret + r[s, a])

    extend(s0, 0, 0.0)
    return np.logaddexp.reduce(returns) if returns else -np.inf


def path_return(r, states, actions):
    return sum(r[s, a] for s, a in zip(states, actions))


# demonstrations with mixed goals (two share goal 3), lengths 1..4
TRAJ = [
    ([0, 1, 3], [0, 1], 3),
    ([2, 1, 3], [2, 1], 3),
    ([0, 2, 3], [1, 0], 3),
    ([1, 2], [0], 2),
    ([0, 3, 0, 1], [2, 1, 0], 1),
    ([6, 6, 4], [2, 1], 4),  # goal 4 is an MDP terminal state: it is the goal here
]


def demos(**kw):
    return mj.Demonstrations([t[0] for t in TRAJ], [t[1] for t in TRAJ], goals=[t[2] for t in TRAJ], **kw)


@pytest.mark.parametrize(
    "make, boundary",
    [(sparse, "goal"), (sparse, "fixed"), (dense, "goal")],
    ids=["sparse-goal", "sparse-fixed", "dense-goal"],
)
def test_goal_log_probs_match_path_enumeration(x64, make, boundary):
    T = 5
    d = demos()
    for method in ("ziebart2008", "causal"):  # the same for deterministic dynamics
        lp = mj.trajectory_log_probs(make(), R, d, horizon=T, method=method, boundary=boundary)
        ref = [path_return(R, s, a) - enumerate_log_z(R, s[0], g, T, boundary) for s, a, g in TRAJ]
        np.testing.assert_allclose(lp, ref, rtol=1e-10, atol=1e-10)


def test_goal_batch_size_and_single_goal_calls_agree(x64):
    d = demos()
    ref = mj.trajectory_log_probs(sparse(), R, d, horizon=5, boundary="goal", goal_batch_size=None)
    for gb in (1, 2, 8):
        lp = mj.trajectory_log_probs(sparse(), R, d, horizon=5, boundary="goal", goal_batch_size=gb)
        np.testing.assert_allclose(lp, ref, rtol=1e-10, atol=1e-12)
    for i, (s, a, g) in enumerate(TRAJ):  # one trajectory at a time, its goal the only terminal
        m = sparse().replace(terminal=jnp.arange(S) == g)  # 4 is then a trap: the same values
        one = mj.trajectory_log_probs(m, R, mj.Demonstrations([s], [a]), horizon=5, boundary="goal")
        np.testing.assert_allclose(one[0], ref[i], rtol=1e-10, atol=1e-12)


def test_infinite_horizon_goals_equal_a_loop_over_goals(x64):
    mdp = sparse()
    d = mj.Demonstrations([[0, 1, 3], [1, 2]], [[0, 1], [0]], goals=[3, 2])
    lp = mj.trajectory_log_probs(mdp, R, d, horizon=None, discount=0.9)
    for i, g in enumerate([3, 2]):
        m = mdp.replace(terminal=jnp.asarray(TERMINAL) | (jnp.arange(S) == g))
        one = mj.trajectory_log_probs(m, R, d[i], horizon=None, discount=0.9)
        np.testing.assert_allclose(lp[i], one[0], rtol=1e-10)


def test_unreachable_goal_is_finite_and_impossible():
    # From 6 only itself, 4 (absorbing) and the dead end 5 are reachable: goal 0 is unreachable
    # (values NEG, the policy there is uniform by convention). Trajectory 1 steps from 2, whence
    # goal 1 is reachable, into the dead end: probability 0, a finite NEG log-probability.
    d = mj.Demonstrations([[6, 6], [2, 5]], [[2], [1]], goals=[0, 1])
    f = lambda r: mj.trajectory_log_probs(sparse(), r, d, horizon=4, boundary="goal")  # noqa: E731
    lp = np.asarray(f(jnp.asarray(R)))
    assert np.all(np.isfinite(lp)) and lp[1] < V.IMPOSSIBLE
    assert lp[0] == pytest.approx(-np.log(3), rel=1e-6)
    grad = jax.grad(lambda r: f(r).sum())(jnp.asarray(R))
    assert np.all(np.isfinite(np.asarray(grad)))
    sv = mj.soft_value_iteration(sparse(), R, horizon=4, boundary="goal", goal=0)
    assert np.all(np.asarray(sv.v[:, 6]) < V.IMPOSSIBLE) and np.all(np.isfinite(np.asarray(sv.v)))


def test_dead_ends_and_non_goal_absorbing_states_get_no_mass():
    sv = mj.soft_value_iteration(sparse(), R, horizon=5, boundary="goal", goal=3)
    D = mj.state_visitation(sparse(), sv.policy, initial=np.eye(S)[0], goal=3)
    np.testing.assert_allclose(np.asarray(D).sum(1), 1.0, rtol=1e-6)
    assert np.all(np.asarray(D[:, [4, 5]]) < 1e-12)  # dead end 5, non-goal terminal 4
    assert float(D[-1, 3]) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_array_equal(np.asarray(sv.policy[:, 5]), 0.0)  # no decision at a dead end
    # boundary="fixed": the dead end is reachable only at the last step (the path stops there)
    fx = mj.soft_value_iteration(sparse(), R, horizon=3, boundary="fixed", goal=3)
    Df = np.asarray(mj.state_visitation(sparse(), fx.policy, initial=np.eye(S)[0], goal=3))
    assert np.all(Df[:-1, 5] < 1e-12) and Df[-1, 5] > 1e-3
    np.testing.assert_allclose(Df.sum(1), 1.0, rtol=1e-6)


def test_goal_argument_equals_a_loop_over_goals(x64, jit_mode):
    goals = np.array([3, 1, 4])
    mdp = sparse()
    sv = jit_mode(lambda r: mj.soft_value_iteration(mdp, r, horizon=4, boundary="goal", goal=goals))(jnp.asarray(R))
    D = jit_mode(lambda p: mj.state_visitation(mdp, p, initial=np.eye(S)[[0, 2, 6]], goal=goals))(sv.policy)
    vi = mj.value_iteration(mdp, R, horizon=4, boundary="shortest_path", goal=goals)
    for i, g in enumerate(goals):
        one = mj.soft_value_iteration(mdp, R, horizon=4, boundary="goal", goal=int(g))
        for x, y in zip(one, sv):
            np.testing.assert_allclose(y[i], x, rtol=1e-10, atol=1e-12)
        vone = mj.value_iteration(mdp, R, horizon=4, boundary="shortest_path", goal=int(g))
        for x, y in zip(vone, vi):
            np.testing.assert_allclose(y[i], x, rtol=1e-10, atol=1e-12)
        d1 = mj.state_visitation(mdp, one.policy, initial=np.eye(S)[[0, 2, 6][i]], goal=int(g))
        np.testing.assert_allclose(D[i], d1, rtol=1e-10, atol=1e-12)
    # goal=None keeps the MDP's own terminal states as the goals (as before goals existed)
    np.testing.assert_allclose(
        mj.soft_value_iteration(mdp, R, horizon=4, boundary="goal").v,
        mj.soft_value_iteration(mdp, R, horizon=4, boundary="goal", goal=4).v,
    )


def test_looping_trajectory_is_rejected_naming_trajectory_and_step():
    d = mj.Demonstrations([[0, 1, 3], [0, 3, 0, 1]], [[0, 1], [2, 1, 0]], goals=[3, 3])
    with pytest.raises(ValueError, match=r"trajectory 1, step 1: reaches its goal 3 and goes on"):
        mj.log_likelihood(sparse(), R, d, horizon=5, boundary="goal")
    with pytest.raises(ValueError, match=r"trajectory 0: goal 9 is out of range"):
        mj.log_likelihood(sparse(), R, mj.Demonstrations([[0, 1]], [[0]], goals=[9]), horizon=5)
    with pytest.raises(ValueError, match=r"goals must have shape \[N\]"):
        mj.Demonstrations([[0, 1]], [[0]], goals=[1, 2])


def test_indexing_and_padding_carry_goals():
    d = demos()
    np.testing.assert_array_equal(d[1:3].goals, [3, 3])
    np.testing.assert_array_equal(d[np.array([5, 0])].goals, [4, 3])
    np.testing.assert_array_equal(d[4].goals, [1])
    assert d[4].states.shape == (1, 4)
    np.testing.assert_array_equal(d.pad_to(7).goals, d.goals)


def test_rematerialised_equals_stored(x64):
    d = demos()
    cases = (dict(boundary="goal"), dict(boundary="shortest_path", receding=True))

    @jax.jit  # both boundaries, stored and rematerialised: one program, one compile
    def all_cases(r):
        return [
            [
                jax.value_and_grad(
                    lambda r: mj.log_likelihood(
                        sparse(), r, d, horizon=7, method="ziebart2008", checkpoint_every=every, **kw
                    )
                )(r)
                # 3: 2 segments of 3 steps + a tail of 1 (receding: 2 + 0); 1: each step
                # checkpointed on its own (what "auto" picks for large MDPs)
                for every in (None, 3, 1)
            ]
            for kw in cases
        ]

    for (ref_v, ref_g), *remat in all_cases(jnp.asarray(R)):
        for v, g in remat:
            np.testing.assert_allclose(v, ref_v, rtol=1e-10)
            np.testing.assert_allclose(g, ref_g, rtol=1e-10, atol=1e-12)
        assert np.abs(np.asarray(ref_g)).max() > 1e-3


def test_auto_checkpointing_stores_small_passes_and_segments_large_ones():
    """checkpoint_every="auto": every step stored while T·S·A·K·batch <= 2^20 elements; else, for
    an MDP whose backups run per action, each step checkpointed on its own (1) while the values
    T·S·batch stay <= AUTO_STORE_VALUES_ELEMENTS; else segments of ⌈√T⌉ steps (the rule in
    maxent_jax/likelihood.py, counted by hand here)."""
    from maxent_jax.likelihood import AUTO_STORE_ELEMENTS, AUTO_STORE_VALUES_ELEMENTS, segment_length
    from maxent_jax.mdp import PER_ACTION_MIN_ELEMENTS

    assert AUTO_STORE_ELEMENTS == 2**20
    small = sparse()  # S·A·K from the arrays' shapes
    S, A, K = np.shape(small.successors)
    assert segment_length(7, "auto", small) is None
    T = AUTO_STORE_ELEMENTS // (S * A * K)  # the last horizon stored
    assert segment_length(T, "auto", small) is None
    assert segment_length(T + 1, "auto", small) == math.isqrt(T) + 1
    assert segment_length(7, "auto", small, batch=AUTO_STORE_ELEMENTS // (7 * S * A * K) + 1) == 3
    dense = mj.TabularMDP(np.full((4, 2, 4), 0.25), np.full(4, 0.25))  # K = 1: a matvec per step
    assert segment_length(AUTO_STORE_ELEMENTS // 8, "auto", dense) is None
    assert segment_length(AUTO_STORE_ELEMENTS // 8 + 1, "auto", dense) == math.isqrt(AUTO_STORE_ELEMENTS // 8) + 1
    assert segment_length(100, "auto") == 10 and segment_length(100, 4, small) == 4
    assert segment_length(100, None) is None
    # large: 2^16 state-action pairs, one successor each (only the shapes count)
    S_big = PER_ACTION_MIN_ELEMENTS // 2
    big = mj.SparseMDP(np.zeros((S_big, 2, 1), np.int32), np.ones((S_big, 2, 1)), np.full(S_big, 1 / S_big))
    assert big.planes().per_action and not small.planes().per_action
    assert segment_length(16, "auto", big) is None  # 16 · 2^16 = 2^20
    assert segment_length(17, "auto", big) == 1 and segment_length(17, "auto", small) is None
    T = AUTO_STORE_VALUES_ELEMENTS // (S_big * 3)  # the last horizon of 3 goals' values stored
    assert segment_length(T, "auto", big, batch=3) == 1
    assert segment_length(T + 1, "auto", big, batch=3) == math.isqrt(T) + 1
    assert segment_length(100, None, big) is None and segment_length(100, 4, big) == 4


def test_goal_gradient_matches_finite_differences(x64):
    d = demos()
    r0 = jnp.asarray(R, jnp.float64)

    def f(r):
        return mj.log_likelihood(
            sparse(),
            r,
            d,
            horizon=5,
            method="ziebart2008",
            boundary="goal",
        )

    g = np.asarray(jax.grad(f)(r0))
    eps = 1e-6
    for s, a in itertools.product(range(S), range(A)):
        if not MASK[s, a]:
            continue
        e = jnp.zeros((S, A), jnp.float64).at[s, a].set(eps)
        fd = (float(f(r0 + e)) - float(f(r0 - e))) / (2 * eps)
        assert g[s, a] == pytest.approx(fd, abs=1e-6)


def test_fit_with_goals_improves_the_goal_conditioned_likelihood():
    mdp = sparse().replace(features=jnp.asarray(RNG.normal(size=(S, A, 2))))
    d = demos()
    res = mj.fit(
        mdp, d, horizon=5, method="ziebart2008", boundary="goal", steps=8, learning_rate=0.1, goal_batch_size=2
    )
    loss = np.asarray(res.history.loss)
    assert np.all(np.isfinite(loss)) and loss[-1] < loss[0]
    ll = mj.log_likelihood(mdp, res.reward, d, horizon=5, method="ziebart2008", boundary="goal")
    assert float(ll) == pytest.approx(-loss[-1], abs=0.05)
    with pytest.raises(ValueError, match="feature_matching"):
        mj.fit(mdp, d, horizon=5, boundary="goal", steps=1, gradient="feature_matching")
