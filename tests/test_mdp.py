"""TabularMDP / SparseMDP: the three linear maps, conversions, edges, pytree behaviour."""

import jax
import jax.numpy as jnp
import numpy as np

import maxent_jax as mj
from conftest import random_dense


def test_dense_and_sparse_maps_agree(x64):
    rng = np.random.default_rng(0)
    arrays = random_dense(rng, 9, 3, num_successors=4, masked=True)
    dense = mj.TabularMDP(**arrays)
    sparse = mj.SparseMDP.from_dense(dense)
    assert sparse.successors.shape == (9, 3, 4)
    v = jnp.asarray(rng.normal(size=9))
    d = jnp.asarray(rng.random((9, 3)))
    P = arrays["transitions"]
    np.testing.assert_allclose(dense.expected_next(v), P @ np.asarray(v), atol=1e-12)
    np.testing.assert_allclose(sparse.expected_next(v), P @ np.asarray(v), atol=1e-12)
    with np.errstate(divide="ignore"):
        ref_log = np.log(P @ np.exp(np.asarray(v)))
    ok = np.isfinite(ref_log)
    np.testing.assert_allclose(np.asarray(dense.log_expected_next(v))[ok], ref_log[ok], atol=1e-12)
    np.testing.assert_allclose(np.asarray(sparse.log_expected_next(v))[ok], ref_log[ok], atol=1e-12)
    np.testing.assert_allclose(dense.push_forward(d), np.einsum("sa,san->n", d, P), atol=1e-12)
    np.testing.assert_allclose(sparse.push_forward(d), np.einsum("sa,san->n", d, P), atol=1e-12)
    np.testing.assert_allclose(sparse.to_dense().transitions, P, atol=1e-15)


def test_action_planes_match_the_public_maps(x64, jit_mode):
    """The [A, S] planes the planners' loops use are the public [S, A] maps transposed; the dense
    forward copy (a transposed P) gives the same push-forward."""
    rng = np.random.default_rng(3)
    arrays = random_dense(rng, 7, 3, num_successors=3, masked=True)
    dense = mj.TabularMDP(**arrays)
    sparse = mj.SparseMDP.from_dense(dense)
    P = arrays["transitions"]
    v = jnp.asarray(rng.normal(size=7))
    d = jnp.asarray(rng.random((7, 3)))
    for mdp in (dense, sparse):
        for copy in (False, True):
            ops = jit_mode(lambda m: m.planes(forward_copy=copy).expected_next(v))(mdp)
            np.testing.assert_allclose(ops, (P @ np.asarray(v)).T, atol=1e-12)
            push = jit_mode(lambda m, x: m.planes(forward_copy=copy).push_forward(x.T))(mdp, d)
            np.testing.assert_allclose(push, np.einsum("sa,san->n", d, P), atol=1e-12)
        planes = mdp.planes()
        np.testing.assert_array_equal(planes.mask, np.asarray(mdp.mask).T)


def test_sparse_duplicates_add_up(x64):
    succ = np.array([[[1, 1]], [[0, 1]]])
    prob = np.array([[[0.4, 0.6]], [[0.5, 0.5]]])
    mdp = mj.SparseMDP(succ, prob, np.array([1.0, 0.0]))
    np.testing.assert_allclose(mdp.to_dense().transitions[0, 0], [0.0, 1.0])
    np.testing.assert_allclose(mdp.push_forward(jnp.array([[1.0], [0.0]])), [0.0, 1.0])


def test_from_edges_builds_a_deterministic_graph():
    src = np.array([0, 0, 1, 2, 2, 2])
    dst = np.array([1, 2, 3, 0, 1, 3])
    ef = np.arange(6.0)[:, None]
    mdp, edge_index = mj.SparseMDP.from_edges(
        src,
        dst,
        num_states=4,
        edge_features=ef,
        state_features=np.eye(4)[:, :2],
        terminal=[False, False, False, True],
        return_edge_index=True,
    )
    assert mdp.num_actions == 3 and mdp.num_successors == 1
    np.testing.assert_array_equal(edge_index, [[0, 1, -1], [2, -1, -1], [3, 4, 5], [-1, -1, -1]])
    np.testing.assert_array_equal(mdp.mask, edge_index >= 0)
    np.testing.assert_array_equal(np.asarray(mdp.successors)[..., 0][edge_index >= 0], dst[edge_index[edge_index >= 0]])
    assert mdp.features.shape == (4, 3, 3)
    np.testing.assert_allclose(mdp.features[2, 2], [0, 0, 5.0])
    sv = mj.soft_value_iteration(mdp, mdp.features @ jnp.array([0.0, 0.0, -1.0]), horizon=4, boundary="goal")
    assert np.all(np.isfinite(sv.policy))


def test_mdps_are_pytrees_that_jit_and_vmap(x64):
    rng = np.random.default_rng(1)
    mdps = [mj.TabularMDP(**random_dense(rng, 4, 2)) for _ in range(3)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *mdps)
    assert isinstance(batch, mj.TabularMDP) and batch.transitions.shape == (3, 4, 2, 4)
    out = jax.jit(jax.vmap(lambda m: m.expected_next(jnp.arange(4.0))))(batch)
    assert out.dtype == jnp.float64
    np.testing.assert_allclose(out[1], mdps[1].expected_next(jnp.arange(4.0)), rtol=1e-12)
    # building an MDP from traced arrays skips the eager checks and works inside jit
    f = jax.jit(lambda P: mj.TabularMDP(P, mdps[0].initial).expected_next(jnp.ones(4)))
    np.testing.assert_allclose(f(mdps[0].transitions), np.ones((4, 2)), rtol=1e-12)


def test_float64_when_x64_is_on(x64):
    mdp = mj.TabularMDP(**random_dense(np.random.default_rng(2), 3, 2))
    assert mdp.transitions.dtype == jnp.float64
    assert mj.soft_value_iteration(mdp, np.zeros(3), horizon=2).v.dtype == jnp.float64


def test_default_is_float32():
    """Without x64 the arrays are float32 (x64 off here explicitly: JAX_ENABLE_X64=1 in the
    environment turns it on for the whole process)."""
    with jax.enable_x64(False):
        mdp = mj.TabularMDP(**random_dense(np.random.default_rng(2), 3, 2))
        assert mdp.transitions.dtype == jnp.float32
