"""A caller's ``jit`` that closes over an MDP makes its arrays XLA constants. The engine keeps
what it derives from them (masks, dead ends, log-probabilities) out of XLA's constant folding
(``mdp.opaque``): folded in XLA's HLO interpreter at compile time it took seconds at 300k states
(benchmarks/routing_scale.py --closed). The results must not change."""

import jax
import jax.extend.core as jex_core
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from conftest import make_dense, make_sparse, pad_to_per_action, random_dense


def _problem(make):
    rng = np.random.default_rng(3)
    mdp = make(random_dense(rng, 7, 3, num_successors=2, masked=True, terminal=True))
    r = jnp.asarray(rng.normal(size=(7, 3)))
    d = mj.sample_demonstrations(
        jax.random.PRNGKey(0), mdp, mj.soft_value_iteration(mdp, r, horizon=4).policy, num_trajectories=4
    )
    states, lengths = np.asarray(d.states), np.asarray(d.lengths)
    goals = states[np.arange(4), lengths]
    lengths = np.array([int(np.argmax(s == g)) for s, g in zip(states, goals)])  # cut at the first visit
    return mdp, mj.Demonstrations(states, d.actions, lengths, goals=goals), r


@pytest.mark.parametrize("make", [make_dense, make_sparse], ids=["dense", "sparse"])
@pytest.mark.parametrize("goal_batch_size", [1, None], ids=["one-goal-at-a-time", "goals-batched"])
def test_closed_over_mdp_equals_mdp_as_argument(x64, make, goal_batch_size):
    mdp, demos, r = _problem(make)

    def ll(r, mdp):
        return mj.log_likelihood(
            mdp, r, demos, horizon=4, method="ziebart2008", boundary="goal", goal_batch_size=goal_batch_size
        )

    closed = jax.jit(jax.value_and_grad(lambda r: ll(r, mdp)))
    argument = jax.jit(jax.value_and_grad(ll))
    (v1, g1), (v2, g2) = closed(r), argument(r, mdp)
    np.testing.assert_allclose(v1, v2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-12)
    # The MDP's arrays reach the program behind a barrier (which XLA drops after its passes).
    assert "optimization_barrier" in closed.lower(r).as_text()


def test_barrier_composes_with_forward_mode_and_vmap(x64):
    mdp, demos, r = _problem(make_sparse)

    def ll(r):
        return mj.log_likelihood(mdp, r, demos, horizon=4, method="ziebart2008", boundary="goal")

    t = jnp.ones_like(r)
    _, jvp = jax.jvp(ll, (r,), (t,))
    np.testing.assert_allclose(jvp, jnp.vdot(jax.grad(ll)(r), t), rtol=1e-10)
    batched = jax.vmap(ll)(jnp.stack([r, 2 * r]))
    np.testing.assert_allclose(batched, [ll(r), ll(2 * r)], rtol=1e-12)


def _constant_reductions(jaxpr, constant_inputs, min_size):
    """The reductions of at least ``min_size`` elements in ``jaxpr`` (and its sub-jaxprs) whose
    inputs all derive from constants alone (``constant_inputs``: which of its inputs are), not
    through an ``optimization_barrier``: what XLA would constant-fold while compiling."""
    const = dict(zip(jaxpr.invars, constant_inputs))
    const.update({v: True for v in jaxpr.constvars})
    found = []
    for eqn in jaxpr.eqns:
        ins = [isinstance(x, jex_core.Literal) or const.get(x, False) for x in eqn.invars]
        name = eqn.primitive.name
        subs = []
        for param in eqn.params.values():
            for p in param if isinstance(param, (tuple, list)) else [param]:
                if isinstance(p, jex_core.ClosedJaxpr):
                    subs.append(p.jaxpr)
                elif isinstance(p, jex_core.Jaxpr):
                    subs.append(p)
        for sub in subs:
            found += _constant_reductions(
                sub, ins if len(sub.invars) == len(ins) else [False] * len(sub.invars), min_size
            )
        if (
            (name.startswith("reduce_") or name in ("argmax", "argmin"))
            and all(ins)
            and eqn.invars
            and np.prod(eqn.invars[0].aval.shape) >= min_size
        ):
            found.append(f"{name} {eqn.invars[0].aval.str_short()}")
        for v in eqn.outvars:
            const[v] = name != "optimization_barrier" and all(ins)
    return found


@pytest.mark.parametrize("goal_batch_size", [1, None], ids=["one-goal-at-a-time", "goals-batched"])
def test_no_reduction_over_the_closed_over_mdp(goal_batch_size):
    """On an MDP whose backups run per action (as the 300k city's), closed over by the jit: no
    reduction left for XLA to fold over the MDP's arrays (the regression: a goal chunk's dead ends
    computed from ``mdp.mask``)."""
    mdp, demos, r = _problem(make_sparse)
    mdp = pad_to_per_action(mdp)
    r = jnp.concatenate([r, jnp.zeros((mdp.num_states - r.shape[0], r.shape[1]), r.dtype)])

    def ll(r):
        return mj.log_likelihood(
            mdp, r, demos, horizon=4, method="ziebart2008", boundary="goal", goal_batch_size=goal_batch_size
        )

    closed = jax.make_jaxpr(jax.value_and_grad(ll))(r)
    assert _constant_reductions(closed.jaxpr, [False], mdp.num_states) == []
    # the checker finds one where there is one
    folded = jax.make_jaxpr(lambda r: r.sum() + mdp.mask.any(-1).sum())(r)
    assert f"reduce_or bool[{mdp.num_states},3]" in _constant_reductions(folded.jaxpr, [False], mdp.num_states)
