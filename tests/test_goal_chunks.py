"""Goals in chunks (``goal_batch_size`` > 1 or None) run as one pass on batch-innermost planes
(``likelihood._finite_log_probs_goals``); one goal at a time (``goal_batch_size=1``) runs the
plain per-goal pass. The two must agree, values and derivatives, for every boundary, on stacked
action planes and on MDPs whose backups run per action (``conftest.pad_to_per_action``: each
goal's trajectories then scored from V_{t+1} at their own states, the reward broadcast to the
values' [S, G] before the scan)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from conftest import make_dense, make_sparse, pad_to_per_action, random_dense

S, A, T = 8, 3, 4


def _problem(make, deterministic, per_action=False):
    rng = np.random.default_rng(11)
    mdp = make(random_dense(rng, S, A, num_successors=2, masked=True, terminal=True, deterministic=deterministic))
    r = jnp.asarray(rng.normal(size=(S, A)))
    d = mj.sample_demonstrations(
        jax.random.PRNGKey(1), mdp, mj.soft_value_iteration(mdp, r, horizon=T).policy, num_trajectories=10
    )
    states, lengths = np.asarray(d.states), np.asarray(d.lengths)
    ends = np.minimum(1 + np.arange(10) % T, lengths)  # various ends, so various goals
    goals = states[np.arange(10), ends]
    lengths = np.array([int(np.argmax(s == g)) for s, g in zip(states, goals)])  # cut at the first visit
    if per_action:
        # zero reward on the padding states, which no trajectory reaches
        mdp = pad_to_per_action(mdp)
        r = jnp.concatenate([r, jnp.zeros((mdp.num_states - S, A), r.dtype)])
    return mdp, mj.Demonstrations(states, d.actions, lengths, goals=goals), r


# Derivatives on two configurations (they are what the second half of the cost buys); values on
# all four.
@pytest.mark.parametrize(
    "make, boundary, method, deterministic, derivatives, per_action",
    [
        (make_sparse, "fixed", "causal", False, False, False),
        (make_sparse, "goal", "ziebart2008", True, True, False),
        (make_dense, "goal", "causal", True, False, False),
        (make_sparse, "shortest_path", "causal", True, True, False),
        (make_sparse, "goal", "ziebart2008", True, True, True),
        (make_sparse, "fixed", "causal", False, True, True),
    ],
    ids=[
        "sparse-fixed",
        "sparse-goal",
        "dense-goal",
        "sparse-shortest_path",
        "per-action-goal",
        "per-action-fixed-stochastic",
    ],
)
def test_goal_chunks_equal_one_goal_at_a_time(x64, make, boundary, method, deterministic, derivatives, per_action):
    mdp, demos, r = _problem(make, deterministic, per_action)
    G = np.unique(np.asarray(demos.goals)).size
    assert G >= 4  # so that chunks of 3 leave a padded last chunk

    def lp(r, goal_batch_size):
        return mj.trajectory_log_probs(
            mdp, r, demos, horizon=T, method=method, boundary=boundary, goal_batch_size=goal_batch_size
        )

    @jax.jit  # one compile for every path and transformation
    def values_jvps_grads(r, t):
        out = []
        for chunk in (1, 3, None):
            f = lambda r: lp(r, chunk)  # noqa: E731
            if derivatives:
                out.append((f(r), jax.jvp(f, (r,), (t,))[1], jax.grad(lambda r: f(r).sum())(r)))
            else:
                out.append((f(r),))
        return out

    t = jnp.asarray(np.random.default_rng(0).normal(size=r.shape))
    (ref, *chunked) = values_jvps_grads(r, t)
    assert all(np.all(np.isfinite(x)) for x in ref)
    for got in chunked:
        for a, b in zip(got, ref):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)
