"""Where the native kernels run under state sharding: on each device's rows, not on all of them.

A state-sharded program (``sharding.shard_states``) on 8 simulated CPU devices, with the kernels
on, is compiled and its per-device program read (``jax.jit(f).lower(...).compile().as_text()``):
every kernel custom call takes ``[S / 8]`` rows of the per-state arrays (only the gathered value
vector is ``[S]``), and the only collectives are the value vector's all-gather ``[S]`` and
reductions of at most ``[S]`` (the cotangents' reduce-scatter, scalars): no array of the MDP is
all-gathered. The results equal the unsharded program's at 1e-10 in float64 (the sharded sums
of the reverse step and of the forward push add the same terms per device and then across
devices, a reordering that float64 leaves at ~1e-16 relative).

The same holds under ``jax.vmap`` over rewards (the kernels run the batch on each device's
rows, the value vector gathered ``[M, S]``), and for a chunk of destinations on the state-sharded
graph (values ``[S, G]``: each device its rows of every column). Goal sharding (``mesh=`` with destinations) runs the
kernels on each device's own destinations, with no all-gather of the MDP or of values.

The checks run in a subprocess (``XLA_FLAGS`` must name the device count before jax starts its
CPU backend; tests/eight_devices.py runs them after tests/test_sharding.py's, in one). The
per-action threshold (``mdp.PER_ACTION_MIN_ELEMENTS``) is lowered there so that the likelihood's
value and reverse kernels run at S = 1024, which keeps the compile short.
"""

import math
import textwrap

import eight_devices
import pytest


def check_placement(hlo, S, n, kinds, dtype, value=None):
    """Assert that in the compiled per-device program ``hlo`` the kernels ``kinds`` (target name
    prefixes after "Mj") run, each on ``[S / n]`` rows (``S`` only in the value vector they gather
    and the rows they scatter into: shaped ``value``, default ``[S]``), and that the only
    all-gathers are of the value vector (``dtype``) and no collective moves more elements than it
    (no array of the MDP, ``[A, S]`` or ``[B, A, S]``, crosses devices). Returns the number of
    kernel calls. Also run by tests/test_multiprocess.py's workers."""
    from maxent_jax._spmd import collectives, kernel_calls

    value = (S,) if value is None else tuple(value)
    calls = kernel_calls(hlo)
    found = {t for t, _, _ in calls}
    for kind in kinds:
        assert any(t.startswith("Mj" + kind) for t in found), (kind, sorted(found))
    for target, outs, ins in calls:
        dims = [d for _, s in ins + outs for d in s]
        assert S // n in dims, (target, ins, outs)  # its own rows
        for _, s in ins + outs:
            assert S not in s or s == value, (target, ins, outs)
    colls = collectives(hlo)
    assert any(op == "all-gather" for op, _ in colls), colls
    for op, outs in colls:
        for t, s in outs:
            if op == "all-gather":  # the value vector, never an array of the MDP
                assert (t, s) == (dtype, value), (op, outs)
            assert math.prod(s) <= math.prod(value), (op, outs)
    return len(calls)


def check_goal_placement(hlo, S, G, kinds):
    """Assert that in the compiled per-device program ``hlo`` of a goal-sharded pass the kernels
    ``kinds`` run and none takes all ``G`` destinations (each device runs its own), and that no
    all-gather moves ``S`` elements or more (the MDP and the values stay on each device; the
    reward's gradient, a sum over the destinations, is all-reduced)."""
    from maxent_jax._spmd import collectives, kernel_calls

    calls = kernel_calls(hlo)
    found = {t for t, _, _ in calls}
    for kind in kinds:
        assert any(t.startswith("Mj" + kind) for t in found), (kind, sorted(found))
    for target, outs, ins in calls:
        assert all(G not in s for _, s in ins + outs), (target, ins, outs)
    for op, outs in collectives(hlo):
        assert op != "all-gather" or all(math.prod(s) < S for _, s in outs), (op, outs)
    return len(calls)


EIGHT_DEVICES = textwrap.dedent(
    r"""
    import sys
    sys.path.insert(0, "tests")
    from test_sharding_placement import check_goal_placement, check_placement
    from maxent_jax._spmd import kernel_calls
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    assert jax.device_count() == 8, jax.devices()
    import maxent_jax as mj
    import maxent_jax.mdp
    from maxent_jax import sharding
    from jax.sharding import NamedSharding, PartitionSpec as P

    maxent_jax.mdp.PER_ACTION_MIN_ELEMENTS = 1  # the likelihood's per-action kernels at S = 1024
    S, A, B, T, N = 1024, 4, 4, 6, 16
    rng = np.random.default_rng(0)
    mdp = mj.SparseMDP(rng.integers(S, size=(S, A, B)), rng.dirichlet(np.ones(B), size=(S, A)),
                       np.full(S, 1 / S), features=rng.normal(size=(S, 3)))
    states = rng.integers(S, size=(N, T + 1))
    actions = rng.integers(A, size=(N, T))
    demos = mj.Demonstrations(states, actions)
    mesh = sharding.batch_mesh()
    sharded = sharding.shard_states(mdp, mesh)
    r = jnp.asarray(rng.normal(size=S))
    r8 = jax.device_put(r, NamedSharding(mesh, P("batch")))

    def close(a, b, what):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-10, atol=1e-12, err_msg=what)

    def grad(m, r):
        return jax.value_and_grad(lambda r: mj.log_likelihood(m, r, demos, horizon=T))(r)

    def forward(m, r):
        res = mj.soft_value_iteration(m, r, horizon=T)
        return res.v, res.policy, mj.state_visitation(m, res.policy)

    # the log-likelihood's gradient (value and reverse kernels), soft values and visitation
    # (policy and push kernels), in one program
    kinds = ("SoftBackupValue", "SoftBackupVjp", "SoftBackupPolicy", "Push")
    f = jax.jit(lambda m, r: (grad(m, r), forward(m, r)))
    n = check_placement(f.lower(sharded, r8).compile().as_text(), S, 8, kinds, "f64")
    one = f(mdp, r)
    assert all(len(x.sharding.device_set) == 1 for x in jax.tree_util.tree_leaves(one))
    close(f(sharded, r8), one, "state-sharded")
    print("ok: state-sharded", n, "kernel calls", flush=True)

    # jax.vmap over M rewards of both: the kernels run the batch on each device's rows
    M = 3
    rs = jnp.asarray(rng.normal(size=(M, S)))
    rs8 = jax.device_put(rs, NamedSharding(mesh, P(None, "batch")))
    f = jax.jit(jax.vmap(lambda m, r: (grad(m, r), forward(m, r)), in_axes=(None, 0)))
    n = check_placement(f.lower(sharded, rs8).compile().as_text(), S, 8, kinds, "f64", value=(M, S))
    close(f(sharded, rs8), f(mdp, rs), "vmap over rewards")
    print("ok: vmap over rewards", n, "kernel calls", flush=True)

    # goal sharding: G destinations over the 8 devices (the model's mesh=), against one device
    G = 24
    acts = rng.integers(A, size=(G, 2))
    path = np.empty((G, 3), int)
    path[:, 0] = rng.integers(S, size=G)
    for t in range(2):
        path[:, t + 1] = np.asarray(mdp.successors)[path[:, t], acts[:, t], rng.integers(B, size=G)]
    goals = np.setdiff1d(np.arange(S), path)[:G]  # no trajectory passes its goal
    gd = mj.Demonstrations(path, acts, lengths=np.full(G, 2), goals=goals)

    # the same destinations on the state-sharded graph (no mesh=): the values [S, G'] of a chunk
    # of G' goals, each device its rows of all the columns
    f = jax.jit(lambda m, r: jax.value_and_grad(
        lambda r: mj.log_likelihood(m, r, gd, horizon=T, boundary="goal"))(r))
    hlo = f.lower(sharded, r8).compile().as_text()
    value = next(ins[0][1] for t, _, ins in kernel_calls(hlo) if t.startswith("MjSoftBackupValue"))
    assert len(value) == 2 and value[0] == S, value
    n = check_placement(hlo, S, 8, ("SoftBackupValue", "SoftBackupVjp"), "f64", value=value)
    close(f(sharded, r8), f(mdp, r), "goal columns on the state-sharded graph")
    print("ok: goal columns on the state-sharded graph", n, "kernel calls", value, flush=True)

    def goal_grad(r, mesh):
        return jax.value_and_grad(lambda r: mj.log_likelihood(mdp, r, gd, horizon=T, boundary="goal",
                                                              mesh=mesh))(r)

    f = jax.jit(lambda r: goal_grad(r, mesh))
    n = check_goal_placement(f.lower(r).compile().as_text(), S, G, ("SoftBackupValue", "SoftBackupVjp"))
    close(f(r), jax.jit(lambda r: goal_grad(r, None))(r), "goal-sharded log-likelihood and gradient")
    print("ok: goal-sharded log-likelihood and gradient", n, "kernel calls", flush=True)

    # the Hessian in 3 weights on the state-sharded graph: its reverse step's tangent lowers the
    # jnp form there (XLA's partitioner splits it; the tangent kernel has no partitioning rule),
    # on one device the kernel; both equal
    def hessian(m, th):
        return jax.hessian(lambda th: mj.log_likelihood(m, m.features @ th, demos, horizon=T))(th)

    th = jnp.asarray([0.3, -0.2, 0.5])
    f = jax.jit(hessian)
    assert "MjSoftBackupVjpTangent" not in f.lower(sharded, th).compile().as_text()
    assert "MjSoftBackupVjpTangent" in f.lower(mdp, th).as_text()
    close(f(sharded, th), f(mdp, th), "state-sharded Hessian")
    print("ok: state-sharded Hessian", flush=True)
    print("ALL OK")
    """
)


eight_devices.register("test_sharding_placement", EIGHT_DEVICES)


@pytest.mark.xdist_group(eight_devices.GROUP)
def test_state_sharded_kernels_run_on_each_devices_rows():
    from maxent_jax import _kernels

    if not _kernels.available():
        pytest.skip("the native kernels are off or have no compiler here")
    assert "ALL OK" in eight_devices.run("test_sharding_placement")


def test_placement_check_fails_on_replicated_kernels():
    # The check itself: a kernel call on all S rows, or an all-gather of the successors, fails it.
    replicated = (
        '  %c = f64[1024]{0} custom-call(%a, %b), custom_call_target="MjSoftBackupValueF64", '
        "operand_layout_constraints={f64[1024]{0}, f64[4,1024]{1,0}}, api_version=4\n"
        "  %g = f64[1024]{0} all-gather(%x), dimensions={0}\n"
    )
    with pytest.raises(AssertionError):
        check_placement(replicated, 1024, 8, ("SoftBackupValue",), "f64")
    gathered = (
        '  %c = f64[128]{0} custom-call(%a, %b), custom_call_target="MjSoftBackupValueF64", '
        "operand_layout_constraints={f64[1024]{0}, f64[4,128]{1,0}}, api_version=4\n"
        "  %g = s32[4,4,1024]{2,1,0} all-gather(%x), dimensions={2}\n"
    )
    with pytest.raises(AssertionError):
        check_placement(gathered, 1024, 8, ("SoftBackupValue",), "f64")
    split = gathered.replace("s32[4,4,1024]{2,1,0}", "f64[1024]{0}")
    assert check_placement(split, 1024, 8, ("SoftBackupValue",), "f64") == 1
    with pytest.raises(AssertionError):  # a kernel asked for and absent
        check_placement(split, 1024, 8, ("SoftBackupVjp",), "f64")
