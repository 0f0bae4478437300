"""Peers benchmark pieces that run without the peers' venv.

maxent_jax against an in-process NumPy re-implementation of imitation's `mce_partition_fh` /
`mce_occupancy_measures` recurrences (written here from their documented equations: V_{T-1} =
logsumexp_a r, Q_t = r + P V_{t+1}, V_t = logsumexp_a Q_t, pi = exp(Q - V), D_0 = initial,
D_{t+1} = sum_a (D_t pi_t[:, a]) @ P[:, a, :]), plus the worker's helpers (dense conversion,
irl-maxent's fixed-iteration stop) and the benchmark generators.
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
import reference as ref

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")
sys.path.insert(0, BENCH)

import _peer_common as pc  # noqa: E402
import _peer_worker as pw  # noqa: E402


def imitation_style_partition(P, r, horizon):
    """V [T, S], Q [T, S, A], pi [T, S, A] by imitation's documented finite-horizon recurrences."""
    S, A, _ = P.shape
    V = np.empty((horizon, S))
    Q = np.empty((horizon, S, A))
    Q[horizon - 1] = np.broadcast_to(r[:, None], (S, A))
    for t in range(horizon - 1, -1, -1):
        if t < horizon - 1:
            Q[t] = r[:, None] + np.einsum("sat,t->sa", P, V[t + 1])
        m = Q[t].max(axis=1)
        V[t] = m + np.log(np.exp(Q[t] - m[:, None]).sum(axis=1))
    return V, Q, np.exp(Q - V[:, :, None])


def imitation_style_occupancy(P, pi, initial):
    """imitation's undiscounted D [T + 1, S] (tests/reference.py holds the recurrence)."""
    return ref.imitation_occupancy(P, initial, pi, 1.0)[0]


@pytest.mark.parametrize("kind,size", [("sparse", 40), ("grid", 5), ("dense", 30)])
def test_visitation_matches_imitation_recurrences_float64(x64, kind, size):
    m = pc.make_mdp(kind, size, seed=3)
    P = pc.to_dense(m)
    T = 12
    _, _, pi = imitation_style_partition(P, m.reward, T)
    D_ref = imitation_style_occupancy(P, pi, m.initial)
    mdp = pc.jax_mdp(m, jnp.float64)
    pass_fn, _ = pc.jax_functions(T)
    D = np.asarray(jax.jit(pass_fn)(mdp, jnp.asarray(m.reward)))
    assert D.dtype == np.float64
    np.testing.assert_allclose(D, D_ref, atol=1e-10, rtol=0)
    sv = mj.soft_value_iteration(mdp, jnp.asarray(m.reward), horizon=T)
    np.testing.assert_allclose(np.asarray(sv.policy), pi, atol=1e-10, rtol=0)


def test_visitation_matches_imitation_recurrences_float32():
    m = pc.random_sparse(64, 4, 4, seed=5)
    T = 20
    _, _, pi = imitation_style_partition(pc.to_dense(m), m.reward, T)
    D_ref = imitation_style_occupancy(pc.to_dense(m), pi, m.initial)
    pass_fn, _ = pc.jax_functions(T)
    D = np.asarray(jax.jit(pass_fn)(pc.jax_mdp(m, jnp.float32), jnp.asarray(m.reward, jnp.float32)))
    assert D.dtype == np.float32
    assert np.abs(D - D_ref).max() < 1e-3


def test_vmapped_batch_matches_loop_of_references(x64):
    ms = [pc.random_sparse(16, 3, 2, seed=i) for i in range(4)]
    T = 6
    pass_fn, _ = pc.jax_functions(T)
    mdps = [pc.jax_mdp(m, jnp.float64) for m in ms]
    stacked = jax.tree_util.tree_map(lambda *l: jnp.stack(l), *mdps)
    rewards = jnp.stack([jnp.asarray(m.reward) for m in ms])
    D = np.asarray(jax.jit(jax.vmap(pass_fn))(stacked, rewards))
    for i, m in enumerate(ms):
        _, _, pi = imitation_style_partition(pc.to_dense(m), m.reward, T)
        np.testing.assert_allclose(D[i], imitation_style_occupancy(pc.to_dense(m), pi, m.initial), atol=1e-10)


def test_numpy_sparse_reference_matches_dense_reference():
    m = pc.gridworld(4, slip=0.2, seed=1)
    T = 9
    pol, D = pc.numpy_mce_sparse(m, T)
    _, _, pi = imitation_style_partition(pc.to_dense(m), m.reward, T)
    np.testing.assert_allclose(pol, pi, atol=1e-12)
    np.testing.assert_allclose(D, imitation_style_occupancy(pc.to_dense(m), pi, m.initial), atol=1e-12)


def test_numpy_dense_reference_matches_imitation_style():
    m = pc.dense_random(7, 3, seed=2)
    T = 6
    pol, D = pc.numpy_mce(m, T)
    _, _, pi = imitation_style_partition(m.transitions, m.reward, T)
    np.testing.assert_allclose(pol, pi, atol=1e-12)
    np.testing.assert_allclose(D, imitation_style_occupancy(m.transitions, pi, m.initial), atol=1e-12)


def test_likelihood_gradient_is_finite_and_matches_finite_differences(x64):
    m = pc.random_sparse(12, 3, 2, seed=2)
    T = 5
    s, a = pc.sample_demos(m, T, 8, seed=4)
    demos = mj.Demonstrations(jnp.asarray(s), jnp.asarray(a))
    mdp = pc.jax_mdp(m, jnp.float64)
    _, grad_fn = pc.jax_functions(T)
    r = jnp.asarray(m.reward)
    g = np.asarray(jax.jit(grad_fn)(mdp, r, demos))
    f = lambda x: float(mj.log_likelihood(mdp, x, demos, horizon=T))  # noqa: E731
    eps = 1e-6
    for k in (0, 5, 11):
        e = jnp.zeros(12).at[k].set(eps)
        assert abs((f(r + e) - f(r - e)) / (2 * eps) - g[k]) < 1e-6


def test_worker_dense_conversion_matches_common():
    m = pc.random_sparse(10, 3, 4, seed=0)
    np.testing.assert_array_equal(pw._dense(m.successors, m.probabilities), pc.to_dense(m))
    np.testing.assert_allclose(pc.to_dense(m).sum(-1), 1.0)


def test_stop_after_runs_a_while_loop_exactly_n_times():
    # irl-maxent loops `while delta > eps:` with delta = np.inf first, then numpy float64 maxima.
    for n in (0, 1, 7):
        stop = pw.StopAfter(n)
        delta, iters = np.inf, 0
        while delta > stop:
            iters += 1
            delta = np.max(np.abs(np.array([1e-30, -2e-30])))  # tiny: would stop a real eps
        assert iters == n
        assert stop.count == n + 1


def test_generators_are_valid_mdps_and_sample_valid_demos():
    for kind, size in (("sparse", 20), ("grid", 4), ("dense", 9)):
        m = pc.make_mdp(kind, size, seed=0)
        pc.jax_mdp(m, jnp.float32).validate()
        s, a = pc.sample_demos(m, 7, 5, seed=0)
        P = pc.to_dense(m)
        assert (P[s[:, :-1], a, s[:, 1:]] > 0).all()
    with pytest.raises(ValueError, match="unknown kind"):
        pc.make_mdp("torus", 3)


def test_bandwidth_and_bytes_model(monkeypatch):
    # a fake clock whose copies take 1, 3, 2 and 5 ms: the best copy (1 ms) moves 2 x nbytes
    ends = iter([1e-3, 3e-3, 2e-3, 5e-3])
    calls = []

    def clock():
        calls.append(None)
        return 0.0 if len(calls) % 2 else next(ends)

    monkeypatch.setattr(pc.time, "perf_counter", clock)
    nbytes = 8 * 2**20
    assert pc.memcpy_bandwidth(nbytes=nbytes, reps=4) == pytest.approx(2 * nbytes / 1e-3)
    assert len(calls) == 8
    m = pc.random_sparse(100, 4, 4)
    assert pc.pass_bytes(m, 10, 4) == 2 * 10 * 100 * 4 * 4 * (4 + 8)
    d = pc.dense_random(8, 2)
    assert pc.pass_bytes(d, 3, 8) == 2 * 3 * 8 * 2 * 8 * 8
