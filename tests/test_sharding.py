"""Tests for maxent_jax.sharding.

The multi-device checks run in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=8``
(the flag must be set before jax initialises its CPU backend; tests/eight_devices.py runs them
with tests/test_sharding_placement.py's in one), in float64, and compare every
sharded result with the same computation on one device at 1e-10: the two paths differ only in
reduction order, which float64 leaves at ~1e-16 relative on any CPU (a float32 comparison of five
Adam steps failed on an AVX2-only CPU at rtol 1e-5).
"""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import eight_devices
import pytest

import maxent_jax as mj
from maxent_jax import sharding


EIGHT_DEVICES = textwrap.dedent(
    r"""
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    assert jax.device_count() == 8, jax.devices()
    import maxent_jax as mj
    from maxent_jax import sharding
    from maxent_jax.sweep import sweep

    def close(a, b, what, rtol=1e-10, atol=1e-12):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol,
                                       err_msg=what)
        print("ok:", what, flush=True)

    mesh = sharding.batch_mesh()
    assert mesh.shape == {"batch": 8}

    # 1. sharded_vmap of a scan, batch 16 (2 per device) and 13 (padded to 16)
    def f(x, w):
        def body(c, _):
            c = 0.9 * c + jnp.tanh(w @ c)
            return c, c.sum()
        return jax.lax.scan(body, x, None, length=6)
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(4, 4)))
    for n in (16, 13):
        xs = jnp.asarray(rng.normal(size=(n, 4)))
        assert xs.dtype == jnp.float64
        out = sharding.sharded_vmap(f, in_axes=(0, None), mesh=mesh)(xs, w)
        ref = jax.jit(jax.vmap(f, in_axes=(0, None)))(xs, w)
        assert out[0].shape == (n, 4) and out[1].shape == (n, 6)
        if n == 16:  # really spread: one block of 2 rows on each of the 8 devices
            assert len(out[0].sharding.device_set) == 8
            assert sorted(s.data.shape for s in out[0].addressable_shards) == [(2, 4)] * 8
        close(out, ref, f"sharded_vmap batch {n}")

    # 2. a sweep over the mesh equals the sweep on one device
    S, A, T = 6, 3, 4
    P = rng.dirichlet(np.ones(S), size=(S, A))
    mdp = mj.TabularMDP(P, np.full(S, 1 / S), features=rng.normal(size=(S, 3)))
    expert = mj.soft_value_iteration(mdp, mdp.features @ np.array([1.0, -0.5, 0.2]), horizon=T)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, expert.policy,
                                     num_trajectories=20)
    grid = dict(horizon=T, learning_rate=[0.05, 0.1, 0.2], l2=[0.0, 0.1], temperature=[1.0, 2.0],
                steps=5)  # 12 points over 8 devices: padded to 16
    one = sweep(mdp, demos, **grid)
    many = sweep(mdp, demos, mesh=mesh, **grid)
    close((many.params, many.history, many.reward), (one.params, one.history, one.reward),
          "sweep over 8 devices")
    for a, b in zip(many.rows, one.rows):
        assert a.keys() == b.keys()
        for k in a:
            assert np.isclose(a[k], b[k], rtol=1e-10, atol=1e-12), (k, a[k], b[k])
    print("ok: sweep rows", flush=True)

    # 3. goal-conditioned passes on a sparse graph, sharded over destinations (the model's
    # goal= / Demonstrations(goals=) with mesh=), against one pass per goal on one device
    S, A = 12, 3
    succ = rng.integers(S, size=(S, A, 1))
    sp = mj.SparseMDP(succ, np.ones((S, A, 1)), np.full(S, 1 / S),
                      features=rng.normal(size=(S, 2)))
    reward = -np.abs(rng.normal(size=S))
    goals = np.array([0, 3, 5, 7, 11])
    origins = np.array([1, 2, 4, 6, 9])
    vals = mj.soft_value_iteration(sp, reward, horizon=8, boundary="goal", goal=goals, mesh=mesh)
    visit = mj.state_visitation(sp, vals.policy, initial=jax.nn.one_hot(origins, S), goal=goals,
                                mesh=mesh)
    for i, g in enumerate(goals):
        m = sp.replace(terminal=jnp.arange(S) == g)
        ref = mj.soft_value_iteration(m, reward, horizon=8, boundary="goal")
        close((vals.policy[i], vals.v[i]), (ref.policy, ref.v), f"goal {g} values")
        d = mj.state_visitation(m, ref.policy, initial=jax.nn.one_hot(origins[i], S))
        close(visit[i], d, f"goal {g} visitation")
    # demonstrations: up to 3 argmax moves of each goal's policy, stopping at the goal
    states = np.repeat(origins[:, None], 4, axis=1)
    actions = np.zeros((len(goals), 3), int)
    lengths = np.zeros(len(goals), int)
    for i, g in enumerate(goals):
        s = int(origins[i])
        for t in range(3):
            if s == g:
                break
            a = int(np.argmax(np.asarray(vals.policy[i, t, s])))
            actions[i, t], s = a, int(succ[s, a, 0])
            states[i, t + 1:], lengths[i] = s, t + 1
    demos = mj.Demonstrations(states, actions, lengths=lengths, goals=goals)
    for kw in (dict(boundary="goal"), dict(boundary="shortest_path", receding=True)):
        lp1 = mj.trajectory_log_probs(sp, reward, demos, horizon=8, **kw)
        lp8 = mj.trajectory_log_probs(sp, reward, demos, horizon=8, mesh=mesh, goal_batch_size=1, **kw)
        close(lp8, lp1, f"log-probs over 8 devices {kw}")
    print("ok: goal-conditioned", flush=True)

    # 4. the state axis of one graph split over the devices, after spatial reordering
    S = 32
    pos = rng.uniform(size=(S, 2))
    order = sharding.spatial_order(pos, 8)
    succ = rng.integers(S, size=(S, A, 2))
    prob = rng.dirichlet(np.ones(2), size=(S, A))
    big = mj.SparseMDP(succ, prob, np.full(S, 1 / S), features=rng.normal(size=(S, 2)))
    r = rng.normal(size=S)
    ref = mj.soft_value_iteration(big, r, horizon=10)
    perm, inverse = sharding.permute_states(big, order)
    sharded = sharding.shard_states(perm, mesh)
    assert len(sharded.successors.sharding.device_set) == 8
    svi = jax.jit(lambda m, r: mj.soft_value_iteration(m, r, horizon=10))
    got = svi(sharded, jnp.asarray(r)[order])
    close(got.v[:, inverse], ref.v, "state-sharded values")
    close(got.policy[:, inverse], ref.policy, "state-sharded policy")
    print("ALL OK")
    """
)


eight_devices.register("test_sharding", EIGHT_DEVICES)


@pytest.mark.slow
@pytest.mark.xdist_group(eight_devices.GROUP)
def test_eight_devices_equal_one_device():
    assert "ALL OK" in eight_devices.run("test_sharding")


# ----------------------------------------------------------------------------------------------
# one device: the same code paths, and input checks


def test_sharded_vmap_on_one_device_equals_vmap():
    def f(x, y, scale):
        return {"a": x * scale + y.sum(), "b": jnp.cumsum(x)}

    xs = jnp.arange(15.0).reshape(5, 3)
    ys = jnp.ones((5, 2))
    out = sharding.sharded_vmap(f, in_axes=(0, 0, None))(xs, ys, 2.0)
    ref = jax.vmap(f, in_axes=(0, 0, None))(xs, ys, 2.0)
    np.testing.assert_array_equal(out["a"], ref["a"])
    np.testing.assert_array_equal(out["b"], ref["b"])


def test_pad_batch_repeats_the_last_entry():
    tree = {"x": jnp.arange(5), "y": jnp.ones((5, 2))}
    padded, n = sharding.pad_batch(tree, 4)
    assert n == 5
    np.testing.assert_array_equal(padded["x"], [0, 1, 2, 3, 4, 4, 4, 4])
    assert padded["y"].shape == (8, 2)
    same, n = sharding.pad_batch(tree, 5)
    assert same is tree and n == 5


def test_spatial_order_groups_nearby_states():
    rng = np.random.default_rng(1)
    # four well-separated clusters of 8 points each, shuffled
    centres = np.array([[0, 0], [10, 0], [0, 10], [10, 10]], float)
    pos = np.concatenate([c + rng.normal(scale=0.5, size=(8, 2)) for c in centres])
    perm = rng.permutation(32)
    pos = pos[perm]
    cluster = (np.arange(32) // 8)[perm]
    order = sharding.spatial_order(pos, 4)
    assert sorted(order.tolist()) == list(range(32))
    blocks = cluster[order].reshape(4, 8)
    assert all(len(set(b)) == 1 for b in blocks)  # each block is one cluster


def test_permute_states_relabels_consistently():
    rng = np.random.default_rng(2)
    S, A = 6, 2
    mdp = mj.SparseMDP(
        rng.integers(S, size=(S, A, 2)),
        rng.dirichlet(np.ones(2), size=(S, A)),
        rng.dirichlet(np.ones(S)),
        features=rng.normal(size=(S, 2)),
    )
    order = rng.permutation(S)
    new, inverse = sharding.permute_states(mdp, order)
    dense, dense_new = mdp.to_dense(), new.to_dense()
    np.testing.assert_allclose(dense_new.transitions, np.asarray(dense.transitions)[order][:, :, order], atol=1e-7)
    np.testing.assert_allclose(new.initial, np.asarray(mdp.initial)[order])
    np.testing.assert_array_equal(inverse[order], np.arange(S))


@pytest.mark.parametrize(
    "call",
    [
        lambda: sharding.batch_mesh([]),
        lambda: sharding.pad_batch({"x": jnp.ones(3), "y": jnp.ones(4)}, 2),
        lambda: sharding.pad_batch({"x": jnp.ones(())}, 2),
        lambda: sharding.sharded_vmap(lambda x: x, in_axes=(1,))(jnp.ones((2, 2))),
        lambda: sharding.sharded_vmap(lambda x: x, in_axes=(None,))(jnp.ones(2)),
        lambda: sharding.sharded_vmap(lambda x, y: x, in_axes=(0, 0))(jnp.ones(2), jnp.ones(3)),
        lambda: sharding.spatial_order(np.zeros((4, 3)), 2),
        lambda: sharding.spatial_order(np.zeros((4, 2)), 3),
    ],
)
def test_bad_input_raises_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_goal_inputs_are_checked():
    S, A = 4, 2
    sp = mj.SparseMDP(np.zeros((S, A, 1), int), np.ones((S, A, 1)), np.full(S, 0.25))
    for goals in ([], [4], [-1], [0.5], [[0]]):
        with pytest.raises(ValueError, match="goal"):
            mj.soft_value_iteration(sp, np.zeros(S), horizon=3, boundary="goal", goal=np.asarray(goals))
    with pytest.raises(ValueError, match="one per goal"):
        mj.state_visitation(sp, np.full((3, S, A), 0.5), initial=np.eye(S)[:2], goal=np.array([2, 3, 1]))


def test_sharded_vmap_batch_size_maps_in_chunks(x64):
    f = lambda x, y: jnp.sin(x) * y  # noqa: E731
    x = jnp.arange(7.0)
    got = sharding.sharded_vmap(f, in_axes=(0, None), batch_size=3)(x, 2.0)
    assert got.dtype == jnp.float64
    np.testing.assert_allclose(got, jax.vmap(f, in_axes=(0, None))(x, 2.0), rtol=1e-12)
