"""MaxEnt++ (``boundary="shortest_path"``) and RHIP (``receding=True``) against plain-NumPy
references of their definitions, on tiny deterministic graphs."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj

# A strongly connected deterministic graph (8 states, 3 actions, a few masked) plus a trap
# state 8 (only a self-loop: no goal reachable from it) and a dead end 9.
S, A = 10, 3
RNG = np.random.default_rng(7)
SUCC = RNG.integers(0, 8, size=(S, A))
SUCC[:8, 0] = (np.arange(8) + 1) % 8  # a ring keeps every goal reachable from 0..7
SUCC[3, 2], SUCC[5, 1] = 8, 9
SUCC[8] = 8
SUCC[9] = 9
MASK = np.ones((S, A), bool)
MASK[[1, 4, 6], [2, 1, 2]] = False
MASK[9] = False
R = -np.abs(RNG.normal(size=(S, A))) - 0.2


def mdp():
    return mj.SparseMDP(SUCC[..., None], np.ones((S, A, 1)), np.full(S, 1 / S), action_mask=MASK)


def bellman_ford(r, goal):
    """Best total reward of any path to ``goal`` (-inf where none), by Bellman-Ford relaxation."""
    v = np.full(S, -np.inf)
    v[goal] = 0.0
    for _ in range(S):
        for s in range(S):
            if s == goal:
                continue
            for a in range(A):
                if MASK[s, a]:
                    v[s] = max(v[s], r[s, a] + v[SUCC[s, a]])
    return v


def soft_backups(r, goal, v_T, steps):
    """``steps`` soft backups from ``v_T`` toward ``goal`` (the goal keeps v_T = 0), in loops."""
    v = v_T.copy()
    for _ in range(steps):
        new = v.copy()
        for s in range(S):
            if s == goal:
                continue
            q = [r[s, a] + v[SUCC[s, a]] for a in range(A) if MASK[s, a]]
            new[s] = np.logaddexp.reduce(q) if q else -np.inf
        v = new
    return v


def rhip_log_prob(r, states, actions, goal, H):
    """Σ_t log π^(H)(a_t | s_t): π^(H)(a|s) ∝ exp(r(s,a) + W(s')) with W = H - 1 soft backups
    from the shortest-path values."""
    w = soft_backups(r, goal, bellman_ford(r, goal), H - 1)
    total = 0.0
    for s, a in zip(states, actions):
        q = np.array([r[s, b] + w[SUCC[s, b]] if MASK[s, b] else -np.inf for b in range(A)])
        total += q[a] - np.logaddexp.reduce(q)
    return total


def route(start, goal, moves):
    """A valid route from ``start``: ``moves`` random moves among those that keep the goal
    reachable, then the ring to the goal."""
    rng = np.random.default_rng(start * 31 + goal)
    states, actions = [start], []
    while len(actions) < moves and states[-1] != goal:
        s = states[-1]
        ok = [a for a in range(A) if MASK[s, a] and SUCC[s, a] < 8]
        a = int(rng.choice(ok))
        states.append(int(SUCC[s, a]))
        actions.append(a)
    while states[-1] != goal:
        actions.append(0)
        states.append(int(SUCC[states[-1], 0]))
    return states, actions


GOALS = [2, 5, 5, 7]
ROUTES = [route(s, g, 4) for s, g in zip([0, 1, 3, 6], GOALS)]


def demos():
    return mj.Demonstrations([r[0] for r in ROUTES], [r[1] for r in ROUTES], goals=GOALS)


def test_shortest_path_boundary_matches_bellman_ford(x64, jit_mode):
    goals = np.array([2, 5, 7])
    vi = jit_mode(lambda r: mj.value_iteration(mdp(), r, horizon=3, boundary="shortest_path", goal=goals))(
        jnp.asarray(R)
    )
    sv = mj.soft_value_iteration(mdp(), R, horizon=3, boundary="shortest_path", goal=goals)
    for i, g in enumerate(goals):
        ref = bellman_ford(R, g)
        reach = np.isfinite(ref)
        assert not reach[8] and not reach[9] and reach[:8].all()
        for v in (np.asarray(vi.v[i]), np.asarray(sv.v[i, -1])):
            np.testing.assert_allclose(v[-1][reach] if v.ndim == 2 else v[reach], ref[reach], rtol=1e-10)
            assert np.all((v[-1] if v.ndim == 2 else v)[~reach] < -1e20)
        # hard values are already converged: every row of the time-indexed V equals V_T
        np.testing.assert_allclose(
            np.asarray(vi.v[i])[:, reach], np.broadcast_to(ref[reach], (4, reach.sum())), rtol=1e-10
        )


@pytest.mark.parametrize("H", [1, 2, 5])
def test_rhip_log_probs_match_numpy_definition(x64, H):
    lp = mj.trajectory_log_probs(
        mdp(), R, demos(), horizon=H, method="ziebart2008", boundary="shortest_path", receding=True
    )
    ref = [rhip_log_prob(R, s[:-1], a, g, H) for (s, a), g in zip(ROUTES, GOALS)]
    assert max(len(a) for _, a in ROUTES) > H or H == 5  # routes longer than the horizon
    np.testing.assert_allclose(lp, ref, rtol=1e-10, atol=1e-10)


def test_maxentpp_equals_maxent_at_convergence(x64):
    # Costs >= 1.7 per move: Σ_a e^r < 0.6 per state, so the weight of the paths still on their
    # way after t steps shrinks like 0.6^t and both boundaries reach the same fixed point.
    r = R - 1.5
    kw = dict(method="ziebart2008")
    T = 60
    goal = mj.log_likelihood(mdp(), r, demos(), horizon=T, boundary="goal", **kw)
    pp = mj.log_likelihood(mdp(), r, demos(), horizon=T, boundary="shortest_path", **kw)
    rhip = mj.log_likelihood(mdp(), r, demos(), horizon=T, boundary="shortest_path", receding=True, **kw)
    # float64: the boundaries differ by the weight of paths still on their way, ~0.6^60 = 5e-14
    np.testing.assert_allclose(pp, goal, atol=1e-10)
    np.testing.assert_allclose(rhip, goal, atol=1e-10)
    # and far from convergence they differ (RHIP with H = 2 is mostly the deterministic planner)
    rhip2 = mj.log_likelihood(mdp(), r, demos(), horizon=2, boundary="shortest_path", receding=True, **kw)
    assert abs(float(rhip2) - float(goal)) > 1e-2


@pytest.mark.parametrize("receding", [False, True])
def test_gradients_match_finite_differences(receding, x64):
    r0 = jnp.asarray(R, jnp.float64)
    H = 3 if receding else 12

    def f(r):
        return mj.log_likelihood(
            mdp(),
            r,
            demos(),
            horizon=H,
            method="ziebart2008",
            boundary="shortest_path",
            receding=receding,
        )

    g = np.asarray(jax.grad(f)(r0))
    eps = 1e-6
    for s, a in itertools.product(range(8), range(A)):
        if not MASK[s, a]:
            continue
        e = jnp.zeros((S, A), jnp.float64).at[s, a].set(eps)
        fd = (float(f(r0 + e)) - float(f(r0 - e))) / (2 * eps)
        assert g[s, a] == pytest.approx(fd, abs=1e-6), (s, a)
    assert np.abs(g).max() > 1e-2 and np.all(np.isfinite(g))


def test_rhip_fit_runs_on_routes_longer_than_the_horizon():
    # costs must stay positive (no positive-reward cycle for the shortest-path boundary):
    # reward = -exp(f @ p) with p learned
    m = mdp().replace(features=jnp.asarray(RNG.normal(size=(S, A, 2))))
    res = mj.fit(
        m,
        demos(),
        horizon=2,
        method="ziebart2008",
        boundary="shortest_path",
        receding=True,
        steps=10,
        learning_rate=0.05,
        reward_model=lambda p, f: -jnp.exp(f @ p),
        params=jnp.zeros(2),
    )
    loss = np.asarray(res.history.loss)
    assert np.all(np.isfinite(loss)) and loss[-1] < loss[0]


def test_option_errors():
    with pytest.raises(ValueError, match="finite horizon"):
        mj.log_likelihood(mdp(), R, demos(), horizon=None, boundary="shortest_path", discount=0.9)
    with pytest.raises(ValueError, match="receding"):
        mj.log_likelihood(mdp(), R, demos(), horizon=None, receding=True, discount=0.9)
    with pytest.raises(ValueError, match="checkpoint_every"):
        mj.log_likelihood(mdp(), R, demos(), horizon=5, checkpoint_every=0)
    with pytest.raises(ValueError, match="goal_batch_size"):
        mj.log_likelihood(mdp(), R, demos(), horizon=5, goal_batch_size=0)


def _cycle_mdp():
    """0 <-> 1 (reward +1 each way: a positive cycle) and 1 -> 2 (the goal, reward -1)."""
    succ = np.array([[1, 1], [0, 2], [2, 2]])
    mask = np.array([[True, False], [True, True], [False, False]])
    r = np.array([[1.0, 0.0], [1.0, -1.0], [0.0, 0.0]])
    return mj.SparseMDP(succ[..., None], np.ones((3, 2, 1)), np.full(3, 1 / 3), action_mask=mask), r


def test_shortest_path_sweeps_stop_after_s_plus_one_without_discount(x64):
    """The boundary's sweeps are plain Bellman-Ford (values rise from NEG to the best path, so
    S sweeps settle every best path of the graph above), and undiscounted they stop by S + 1
    whatever max_iterations says: a positive cycle (which makes the best path unbounded) then
    costs S + 1 sweeps, not max_iterations. Discounted, the values converge geometrically and
    are not cut at S + 1."""
    for g in (2, 5, 7):
        ref = bellman_ford(R, g)
        reach = np.isfinite(ref)
        vi = mj.value_iteration(mdp(), R, horizon=1, boundary="shortest_path", goal=g, max_iterations=S)
        np.testing.assert_allclose(np.asarray(vi.v[-1])[reach], ref[reach], rtol=1e-12)

    cycle, r = _cycle_mdp()

    def boundary(max_iterations, discount=1.0):
        vi = mj.value_iteration(
            cycle, r, horizon=1, boundary="shortest_path", goal=2, discount=discount, max_iterations=max_iterations
        )
        return np.asarray(vi.v[-1])

    capped = boundary(10_000)
    np.testing.assert_array_equal(capped, boundary(4))  # S + 1 = 4 sweeps either way
    assert not np.array_equal(capped, boundary(3))  # the cycle still raises the values there
    # Discounted: the fixed point v = max_a r + γ v(s') of the cycle (NumPy, to convergence).
    gamma, v = 0.9, np.array([-1e30, -1e30, 0.0])
    for _ in range(2000):
        v = np.array([r[0, 0] + gamma * v[1], max(r[1, 0] + gamma * v[0], r[1, 1] + gamma * v[2]), 0.0])
    np.testing.assert_allclose(boundary(10_000, gamma), v, rtol=1e-10)
