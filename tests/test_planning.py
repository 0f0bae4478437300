"""soft_value_iteration and value_iteration against brute force and a plain NumPy reference."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
import reference as ref
from conftest import make_dense, make_sparse, random_dense


def _r_sa(arrays, reward):
    S, A, _ = arrays["transitions"].shape
    return reward if reward.ndim == 2 else np.repeat(reward[:, None], A, 1)


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
@pytest.mark.parametrize("boundary", ["fixed", "goal"])
@pytest.mark.parametrize("reward_kind", ["state", "state_action"])
@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_matches_numpy_reference_on_stochastic_mdps(x64, mdp_kind, method, boundary, reward_kind, discount):
    rng = np.random.default_rng(hash((method, boundary, reward_kind, discount)) % 2**32)
    arrays = random_dense(rng, 6, 3, num_successors=3, masked=True, terminal=True)
    reward = rng.normal(size=(6,) if reward_kind == "state" else (6, 3))
    mdp = mdp_kind(arrays)
    T = 5
    out = mj.soft_value_iteration(mdp, reward, horizon=T, method=method, boundary=boundary, discount=discount)
    Q, V, pi = ref.soft_values(
        arrays["transitions"],
        _r_sa(arrays, reward),
        T,
        method=method,
        discount=discount,
        mask=arrays["action_mask"],
        terminal=arrays["terminal"],
        boundary=boundary,
    )
    finite = np.isfinite(V)
    np.testing.assert_allclose(np.asarray(out.v)[finite], V[finite], rtol=0, atol=1e-8)
    assert np.all(np.asarray(out.v)[~finite] < -1e29)  # unreachable goal: large finite negative
    reach = np.isfinite(V[:-1])
    np.testing.assert_allclose(np.asarray(out.policy)[reach], pi[reach], atol=1e-8)
    qf = np.isfinite(Q)
    np.testing.assert_allclose(np.asarray(out.q)[qf], Q[qf], atol=1e-8)
    assert out.policy.shape == (T, 6, 3) and out.v.shape == (T + 1, 6)


@pytest.mark.parametrize("boundary", ["fixed", "goal"])
@pytest.mark.parametrize("masked", [False, True])
def test_deterministic_ziebart2008_equals_path_enumeration(x64, mdp_kind, boundary, masked):
    """P(ζ) ∝ exp(θ·f_ζ): visitation and path log-probabilities by exhaustive enumeration."""
    rng = np.random.default_rng(3 + masked)
    S, A, T = 5, 3, 4
    arrays = random_dense(rng, S, A, deterministic=True, masked=masked, terminal=True)
    mdp = mdp_kind(arrays)
    theta = rng.normal(size=3)
    reward = arrays["features"] @ theta
    paths = ref.enumerate_paths(
        arrays["transitions"],
        _r_sa(arrays, reward),
        arrays["initial"],
        T,
        mask=arrays["action_mask"],
        terminal=arrays["terminal"],
        boundary=boundary,
    )
    D_brute = np.zeros((T + 1, S))
    for states, actions, p, _ in paths:
        for t in range(T + 1):
            D_brute[t, states[min(t, len(states) - 1)]] += p
    for method in ("ziebart2008", "causal"):  # identical for deterministic dynamics
        sv = mj.soft_value_iteration(mdp, reward, horizon=T, method=method, boundary=boundary)
        init = arrays["initial"]
        if boundary == "goal":  # condition on starts from which a goal is reachable
            ok = np.asarray(sv.v[0]) > -1e29
            init = np.where(ok, init, 0.0) / np.where(ok, init, 0.0).sum()
        D = mj.state_visitation(mdp, sv.policy, initial=init)
        brute = D_brute / D_brute[0].sum() if boundary == "goal" else D_brute
        np.testing.assert_allclose(np.asarray(D), brute, atol=1e-10)
        # log-likelihood of each enumerated path = R(ζ) - log Z(s0)
        chosen = paths[:: max(1, len(paths) // 25)]
        demos = mj.Demonstrations([list(s) for s, _, _, _ in chosen], [list(a) for _, a, _, _ in chosen])
        lp = mj.trajectory_log_probs(mdp, reward, demos, horizon=T, method=method, boundary=boundary)
        np.testing.assert_allclose(np.asarray(lp), [l for *_, l in chosen], atol=1e-10)


def test_dense_and_sparse_agree_float32():
    # float32 is the point here (float64 agreement: test_matches_numpy_reference_on_stochastic_mdps)
    rng = np.random.default_rng(7)
    S, A, B, T = 20, 4, 4, 30
    arrays = random_dense(rng, S, A, num_successors=B, masked=True, terminal=True)
    reward = rng.normal(size=(S, A))
    a = mj.soft_value_iteration(make_dense(arrays), reward, horizon=T)
    b = mj.soft_value_iteration(make_sparse(arrays), reward, horizon=T)
    assert a.policy.dtype == jnp.float32
    # Each backup rounds a logsumexp over A actions and an expectation over B successors (dense:
    # S terms, most of them 0): a relative error of at most ~(A + B + 2) eps of |V|; errors carry
    # through later backups as weighted averages (no growth), so after T steps
    # |V_dense - V_sparse| <= T (A + B + 2) eps max|V|, and pi = exp(Q - V) errs by twice that.
    v = np.abs(np.asarray(a.v)[np.isfinite(np.asarray(a.v))])
    bound = T * (A + B + 2) * np.finfo(np.float32).eps * v.max()
    np.testing.assert_allclose(a.v, b.v, rtol=0, atol=bound)
    np.testing.assert_allclose(a.policy, b.policy, rtol=0, atol=2 * bound)


def test_jit_and_no_jit_agree(x64, jit_mode):
    rng = np.random.default_rng(1)
    arrays = random_dense(rng, 8, 3, num_successors=3, masked=True, terminal=True)
    mdp = make_sparse(arrays)
    reward = jnp.asarray(rng.normal(size=8))

    def f(r):
        sv = mj.soft_value_iteration(mdp, r, horizon=6, method="ziebart2008")
        return sv.v, mj.state_visitation(mdp, sv.policy)

    v_ref, d_ref = jax.jit(f)(reward)
    v, d = jit_mode(f)(reward)
    assert v.dtype == jnp.float64
    np.testing.assert_allclose(v, v_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d, d_ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
def test_infinite_horizon_fixed_point_and_implicit_gradient(x64, mdp_kind, method):
    rng = np.random.default_rng(11)
    arrays = random_dense(rng, 7, 3, num_successors=3, masked=True)
    mdp = mdp_kind(arrays)
    reward = rng.normal(size=(7, 3))
    gamma = 0.9
    sv = mj.soft_value_iteration(mdp, reward, horizon=None, discount=gamma, method=method, tol=1e-13)
    assert sv.policy.shape == (7, 3) and sv.v.shape == (7,)
    if method == "causal":
        V, pi = ref.stationary_soft_values(arrays["transitions"], reward, gamma, mask=arrays["action_mask"])
        np.testing.assert_allclose(sv.v, V, atol=1e-9)
        np.testing.assert_allclose(sv.policy, np.where(arrays["action_mask"], pi, 0), atol=1e-9)
    # long finite horizon converges to the fixed point
    long = mj.soft_value_iteration(mdp, reward, horizon=400, discount=gamma, method=method)
    np.testing.assert_allclose(long.v[0], sv.v, atol=1e-8)
    # implicit gradient (custom_root) against central finite differences
    w = jnp.asarray(rng.normal(size=7))

    def f(r):
        return mj.soft_value_iteration(mdp, r, horizon=None, discount=gamma, method=method, tol=1e-13).v @ w

    g = jax.grad(f)(jnp.asarray(reward))
    eps = 1e-6
    fd = np.zeros((7, 3))
    for s in range(7):
        for a in range(3):
            e = np.zeros((7, 3))
            e[s, a] = eps
            fd[s, a] = (f(reward + e) - f(reward - e)) / (2 * eps)
    np.testing.assert_allclose(g, fd, atol=1e-6)
    # and the discount is differentiable too
    gd = jax.grad(lambda d: mj.soft_value_iteration(mdp, reward, horizon=None, discount=d, tol=1e-13).v.sum())(gamma)
    fdd = (
        mj.soft_value_iteration(mdp, reward, horizon=None, discount=gamma + eps, tol=1e-13).v.sum()
        - mj.soft_value_iteration(mdp, reward, horizon=None, discount=gamma - eps, tol=1e-13).v.sum()
    ) / (2 * eps)
    np.testing.assert_allclose(gd, fdd, rtol=1e-6)


@pytest.mark.slow
def test_stability_float32_large_rewards_long_horizon_masks():
    rng = np.random.default_rng(5)
    S, A, T = 40, 4, 1000
    arrays = random_dense(rng, S, A, num_successors=3, masked=True, terminal=True)
    reward = jnp.asarray(rng.normal(size=(S, A)) * 1e3, jnp.float32)
    configs = [
        (kind, method, boundary)
        for kind in ("dense", "sparse")
        for method in ("causal", "ziebart2008")
        for boundary in ("fixed", "goal")
    ]

    @jax.jit  # all eight configurations in one program: one compile, not sixteen
    def run(mdps, reward):
        out = []
        for kind, method, boundary in configs:
            sv = mj.soft_value_iteration(mdps[kind], reward, horizon=T, method=method, boundary=boundary)
            out.append((sv, mj.state_visitation(mdps[kind], sv.policy)))
        return out

    mdps = {"dense": make_dense(arrays), "sparse": make_sparse(arrays)}
    for (kind, method, boundary), (sv, D) in zip(configs, run(mdps, reward)):
        mdp = mdps[kind]
        assert sv.v.dtype == jnp.float32
        assert np.all(np.isfinite(sv.v)) and np.all(np.isfinite(sv.q)) and np.all(np.isfinite(sv.policy))
        np.testing.assert_allclose(sv.policy.sum(-1), 1.0, atol=1e-5)
        assert np.all(np.asarray(sv.policy)[:, ~np.asarray(mdp.mask)] == 0)
        assert np.all(np.isfinite(D))
        if boundary == "fixed":
            np.testing.assert_allclose(D.sum(-1), 1.0, atol=1e-4)
    mdp = make_sparse(arrays)
    demos = mj.sample_demonstrations(
        jax.random.PRNGKey(0), mdp, mj.soft_value_iteration(mdp, reward, horizon=T).policy, num_trajectories=8
    )
    loss, grad = jax.value_and_grad(lambda r: mj.log_likelihood(mdp, r, demos, horizon=T))(reward)
    assert np.isfinite(loss) and np.all(np.isfinite(grad))


def test_masked_actions_have_finite_gradients(mdp_kind):
    """The gradient of where(mask, x, NEG) and of all-masked rows must stay finite."""
    rng = np.random.default_rng(2)
    arrays = random_dense(rng, 6, 3, num_successors=2, masked=True, terminal=True)
    mdp = mdp_kind(arrays)
    for method in ("causal", "ziebart2008"):
        for boundary in ("fixed", "goal"):

            def f(r):
                sv = mj.soft_value_iteration(mdp, r, horizon=5, method=method, boundary=boundary)
                return jnp.sum(sv.policy * jnp.arange(3.0)) + jnp.sum(jnp.where(sv.v > -1e29, sv.v, 0.0))

            g = jax.grad(f)(jnp.asarray(rng.normal(size=(6, 3)), jnp.float32))
            assert np.all(np.isfinite(g))
            assert np.all(np.asarray(g)[~arrays["action_mask"]] == 0)


def test_value_iteration_against_numpy(x64, mdp_kind):
    rng = np.random.default_rng(4)
    arrays = random_dense(rng, 6, 3, num_successors=3, masked=True, terminal=True)
    mdp = mdp_kind(arrays)
    reward = rng.normal(size=(6, 3))
    T = 6
    out = mj.value_iteration(mdp, reward, horizon=T)
    P, mask, term = arrays["transitions"], arrays["action_mask"], arrays["terminal"]
    V = np.zeros(6)
    for t in reversed(range(T)):
        Q = np.where(mask, reward + P @ V, -np.inf)
        V = np.where(term, 0.0, Q.max(1))
        np.testing.assert_allclose(out.v[t], V, atol=1e-10)
        chosen = np.asarray(out.policy[t]).argmax(1)
        ok = ~term
        np.testing.assert_allclose(Q[ok, chosen[ok]], V[ok], atol=1e-10)


def test_vmap_over_mdps_and_rewards_equals_loop(x64):
    rng = np.random.default_rng(9)
    mdps = [make_sparse(random_dense(rng, 10, 3, num_successors=2)) for _ in range(4)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *mdps)
    rewards = jnp.asarray(rng.normal(size=(4, 10)))
    f = lambda m, r: mj.soft_value_iteration(m, r, horizon=7).v  # noqa: E731
    batched = jax.vmap(f)(batch, rewards)
    looped = jnp.stack([f(m, r) for m, r in zip(mdps, rewards)])
    assert batched.dtype == jnp.float64
    np.testing.assert_allclose(batched, looped, rtol=1e-10, atol=1e-12)
    # vmap over discounts (a hyperparameter) of one MDP
    ds = jnp.array([0.5, 0.9, 1.0])
    batched = jax.vmap(lambda d: mj.soft_value_iteration(mdps[0], rewards[0], horizon=7, discount=d).v)(ds)
    looped = jnp.stack([mj.soft_value_iteration(mdps[0], rewards[0], horizon=7, discount=d).v for d in ds])
    np.testing.assert_allclose(batched, looped, rtol=1e-10, atol=1e-12)


def test_log_policy_at_gathers_the_backups_log_policy(x64, jit_mode, mdp_kind):
    """The log-likelihood's per-demonstration log π (planning.log_policy_at) equals the full
    log-policy plane at every (s, a), masked actions, terminal states and impossible q included."""
    from maxent_jax import planning

    rng = np.random.default_rng(11)
    arrays = random_dense(rng, 7, 3, num_successors=3, masked=True, terminal=True)
    mdp = mdp_kind(arrays)
    r_as = jnp.asarray(rng.normal(size=(3, 7)))
    v_next = jnp.asarray(rng.normal(size=7)).at[2].set(-1e30)  # an impossible successor value
    s = jnp.repeat(jnp.arange(7), 3)
    a = jnp.tile(jnp.arange(3), 7)

    def both(m):
        ops = m.planes()
        b = planning.soft_backup(ops, r_as, v_next, 1.0, "causal")
        return b.log_policy[a, s], planning.log_policy_at(ops, b, s, a)

    full, gathered = jit_mode(both)(mdp)
    np.testing.assert_array_equal(np.asarray(gathered), np.asarray(full))
    assert np.all(np.isfinite(np.asarray(full)))


def _backup_case(successors):
    """7 states, 3 actions: masked actions, terminal states, a dead end (state 3: no valid
    action, not terminal), one successor per action (deterministic) or up to three."""
    rng = np.random.default_rng(12 + successors)
    arrays = random_dense(
        rng, 7, 3, num_successors=successors, masked=True, terminal=True, deterministic=successors == 1
    )
    arrays["action_mask"][3] = False
    arrays["transitions"][3] = 0.0
    arrays["terminal"][3] = False
    r_as = jnp.asarray(rng.normal(size=(3, 7)))
    v_next = jnp.asarray(rng.normal(size=7)).at[2].set(-1e30)  # an impossible successor value
    return arrays, r_as, v_next


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
@pytest.mark.parametrize("successors", [1, 3])
def test_per_action_backup_equals_the_planes_backup(x64, jit_mode, mdp_kind, method, successors, monkeypatch):
    """soft_backup per action (large MDPs) equals it on stacked planes (small MDPs) in every output,
    and log π from V_{t+1} at given states (planning.log_policy_from_next, what the likelihood's
    scan scores per action) equals the full log-policy plane at every (s, a): masked actions, a
    dead end, terminal states, an impossible successor value, one successor per action (log P
    folded into the reward once) and several, scalar and per-state discounts."""
    from maxent_jax import mdp as mdp_module
    from maxent_jax import planning

    arrays, r_as, v_next = _backup_case(successors)
    mdp = mdp_kind(arrays)
    s = jnp.repeat(jnp.arange(7), 3)
    a = jnp.tile(jnp.arange(3), 7)
    for discount in (jnp.asarray(0.9), jnp.linspace(0.5, 1.0, 7)):

        def backup(m, d):
            ops = m.planes()
            b = planning.soft_backup(ops, r_as, v_next, d, method)
            inputs = planning.backup_inputs(ops, r_as, d, method)
            return b, planning.log_policy_from_next(ops, inputs, v_next, d, s, a, method)

        per_action_flags, outs = [], []
        for threshold in (1 << 30, 0):
            monkeypatch.setattr(mdp_module, "PER_ACTION_MIN_ELEMENTS", threshold)
            per_action_flags.append(mdp.planes().per_action)
            b, chosen = jit_mode(lambda m, d: backup(m, d))(mdp, discount)  # a fresh trace each time
            outs.append((b, chosen))
            # The same arithmetic on N entries instead of [A, S] planes; float64 rounding only.
            np.testing.assert_allclose(np.asarray(chosen), np.asarray(b.log_policy[a, s]), rtol=1e-12, atol=1e-12)
            assert np.all(np.isfinite(np.asarray(b.log_policy)))
            assert np.all(np.asarray(chosen)[~np.asarray(arrays["action_mask"])[s, a]] == -1e30)
        assert per_action_flags == [False, True]
        for planes, per_action in zip(outs[0][0], outs[1][0]):
            np.testing.assert_allclose(np.asarray(per_action), np.asarray(planes), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
@pytest.mark.parametrize("successors", [1, 3])
def test_per_action_continuations_equal_the_planes(x64, mdp_kind, method, successors):
    """``Planes.continuations`` (one array per action, what soft_backup runs on per action) plus
    ``continuation_offsets`` equal ``expected_next`` / ``log_expected_next``, for plain planes
    (values [S]) and batch planes (values [S, M]); ``continuation_planes`` stacks them and
    ``continuation_at`` equals them at given (state, action) pairs, shared by the batch or each
    column's own (per-column states [N, M], what a chunk of goals scores)."""
    from maxent_jax import _batching

    arrays, _, v_next = _backup_case(successors)
    mdp = mdp_kind(arrays)
    vs = jnp.stack([v_next, 0.5 * v_next.at[2].set(0.3), -v_next.at[2].set(1.0)], axis=-1)  # [S, 3]
    s = jnp.array([0, 3, 6, 6, 1])
    s_cols = jnp.stack([s, s[::-1], jnp.roll(s, 2)], axis=-1)  # [N, M]: column m's own states
    a_cols = jnp.asarray(np.arange(15).reshape(5, 3) % 3)
    has_offsets = []

    @jax.jit  # one program (eagerly, each small op compiled on its own: most of the test's time)
    def maps(mdp, v_next, vs):
        out = []
        for ops, v in ((mdp.planes(), v_next), (_batching.batch_planes(mdp), vs)):
            offsets = ops.continuation_offsets(method)
            has_offsets.append(offsets is not None)
            out.append(
                dict(
                    planes=ops.expected_next(v) if method == "causal" else ops.log_expected_next(v),
                    offsets=offsets,
                    conts=ops.continuations(v, method),
                    stacked=ops.continuation_planes(v, method),
                    at=[ops.continuation_at(v, s, jnp.full(s.shape, a), method) for a in range(3)],
                )
            )
        cols = _batching.batch_planes(mdp)
        return out, cols.continuation_planes(vs, method), cols.continuation_at(vs, s_cols, a_cols, method)

    out, stacked_cols, at_cols = maps(mdp, v_next, vs)
    if isinstance(mdp, mj.SparseMDP) and successors == 1 and method == "ziebart2008":
        assert has_offsets == [True, True]  # log P leaves the loop for one successor per action
    for r in out:
        for a in range(3):
            c = r["conts"][a] if r["offsets"] is None else r["conts"][a] + r["offsets"][a]
            np.testing.assert_allclose(np.asarray(c), np.asarray(r["planes"][a]), rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(np.asarray(r["stacked"][a]), np.asarray(r["conts"][a]))
            np.testing.assert_allclose(
                np.asarray(r["at"][a]), np.asarray(r["conts"][a])[np.asarray(s)], rtol=1e-12, atol=1e-12
            )
    st = np.asarray(stacked_cols)
    ref = [[st[a_cols[n, m], s_cols[n, m], m] for m in range(3)] for n in range(5)]
    np.testing.assert_allclose(np.asarray(at_cols), np.asarray(ref), rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# The infinite-horizon stopping rule: tol bounds the error of what is returned.


def _solver_case(seed, S=8, A=3):
    rng = np.random.default_rng(seed)
    arrays = random_dense(rng, S, A, num_successors=3)
    return arrays, rng.normal(size=(S, A))


@pytest.mark.parametrize("gamma", [0.95, 0.99])
def test_default_tol_bounds_the_error_of_values_and_occupancy(x64, mdp_kind, gamma):
    arrays, reward = _solver_case(3)
    P = arrays["transitions"]
    mdp = mdp_kind(arrays)
    sv = mj.soft_value_iteration(mdp, reward, horizon=None, discount=gamma)
    assert bool(sv.converged)
    pi = np.asarray(sv.policy)
    v_star = ref.soft_policy_values(P, reward, gamma, pi)
    # before: stopping on the step size alone left V off by up to 7.7e-2 at γ = 0.99
    assert np.abs(np.asarray(sv.v) - v_star).max() <= 1e-6
    hard = mj.value_iteration(mdp, reward, horizon=None, discount=gamma)
    pg = np.asarray(hard.policy)
    v_hard = np.linalg.solve(np.eye(8) - gamma * np.einsum("sa,san->sn", pg, P), (pg * reward).sum(1))
    assert bool(hard.converged) and np.abs(np.asarray(hard.v) - v_hard).max() <= 1e-6
    d = np.asarray(mj.discounted_occupancy(mdp, sv.policy, discount=gamma))
    d_star = ref.discounted_occupancy(P, pi, arrays["initial"], gamma)
    assert np.abs(d - d_star).sum() <= 1e-6
    assert abs(d.sum() - 1 / (1 - gamma)) <= 1e-6  # before: 19.9995 instead of 20 at γ = 0.95
    dsa = np.asarray(mj.discounted_state_action_occupancy(mdp, sv.policy, discount=gamma))
    assert np.abs(dsa - d_star[:, None] * pi).sum() <= 1e-6


def test_gradients_through_the_default_tol_solve_match_the_dense_derivative(x64):
    arrays, reward = _solver_case(4)
    P, gamma = arrays["transitions"], 0.99
    mdp = mj.TabularMDP(**arrays)
    w = np.random.default_rng(0).normal(size=8)
    g = jax.grad(lambda r: mj.soft_value_iteration(mdp, r, horizon=None, discount=gamma).v @ w)(jnp.asarray(reward))
    pi = np.asarray(mj.soft_value_iteration(mdp, reward, horizon=None, discount=gamma).policy)
    # dV*(s)/dr(s', a') = [(I - γ P_π)^-1]_{s s'} π(a'|s')
    M = np.linalg.inv(np.eye(8) - gamma * np.einsum("sa,san->sn", pi, P))
    np.testing.assert_allclose(g, (w @ M)[:, None] * pi, atol=1e-6)
    # the transposed (occupancy) solve: dd/dγ = (I - γ P_πᵀ)^-1 P_πᵀ d
    gd = jax.grad(lambda gm: mj.discounted_occupancy(mdp, jnp.asarray(pi), discount=gm) @ w)(gamma)
    P_pi = np.einsum("sa,san->sn", pi, P)
    d = ref.discounted_occupancy(P, pi, arrays["initial"], gamma)
    ref_gd = w @ np.linalg.solve(np.eye(8) - gamma * P_pi.T, P_pi.T @ d)
    np.testing.assert_allclose(gd, ref_gd, rtol=1e-6)


def test_float32_gets_within_rounding_of_the_fixed_point_without_a_warning():
    arrays, reward = _solver_case(5)
    gamma = 0.99
    with jax.enable_x64(True):
        exact = mj.soft_value_iteration(mj.TabularMDP(**arrays), reward, horizon=None, discount=gamma, tol=1e-12)
        v_star = np.asarray(exact.v)
    with warnings.catch_warnings():
        warnings.simplefilter("error", mj.ConvergenceWarning)
        sv = mj.soft_value_iteration(mj.TabularMDP(**arrays), reward, horizon=None, discount=gamma)
    assert sv.v.dtype == jnp.float32 and bool(sv.converged)
    # the documented float32 figure: about eps·|V|/(1-γ)
    bound = np.finfo(np.float32).eps * np.abs(v_star).max() / (1 - gamma)
    assert np.abs(np.asarray(sv.v, np.float64) - v_star).max() <= 2 * bound


def test_max_iterations_without_tol_is_reported():
    arrays, reward = _solver_case(6)
    mdp = mj.TabularMDP(**arrays)
    kw = dict(horizon=None, discount=0.99, max_iterations=5)
    with pytest.warns(mj.ConvergenceWarning, match="max_iterations=5"):
        sv = mj.soft_value_iteration(mdp, reward, **kw)
    assert not bool(sv.converged)
    with pytest.warns(mj.ConvergenceWarning):
        assert not bool(mj.value_iteration(mdp, reward, **kw).converged)
    pi = jnp.full((8, 3), 1 / 3)
    with pytest.warns(mj.ConvergenceWarning):
        mj.discounted_occupancy(mdp, pi, discount=0.99, max_iterations=5)
    # under jit nothing can warn: the flag travels in the result
    flags = jax.jit(
        lambda r: (
            mj.soft_value_iteration(mdp, r, **kw).converged,
            mj.soft_value_iteration(mdp, r, horizon=None, discount=0.99).converged,
            mj.discounted_state_action_occupancy(mdp, pi, discount=0.99, max_iterations=5, return_converged=True)[1],
        )
    )
    assert [bool(f) for f in flags(jnp.asarray(reward, jnp.float32))] == [False, True, False]
    assert bool(mj.soft_value_iteration(mdp, reward, horizon=4).converged)  # finite: always
