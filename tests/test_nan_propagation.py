"""A NaN or +inf in the reward, the features, the parameters or the dynamics, traced under
``jax.jit`` (where the eager checks cannot see it), gives NaN in every public function's output
and in its gradient, as jnp arithmetic carries it: never a finite number such as the
uniform-policy log-likelihood that masking NaN as an impossible action used to give.

Each case compiles one program that runs the public API on traced inputs ``(theta, features,
r_extra, dynamics)`` (reward = features @ theta + r_extra) and calls it with clean inputs (every
output and gradient finite: masked actions, terminal states and a dead end stay NaN-free) and
then with one bad entry at the first demonstrated (state, action). Dense and sparse MDPs, and a
sparse MDP large enough that the likelihood's backups run per action (the native kernels' path);
the native kernels on and off (``MAXENT_JAX_NATIVE``, read when a program is lowered: each case
jits a fresh function).

+inf is injected where jnp arithmetic turns it into NaN: into a reward that the softmax then
meets as inf - inf, into positive features and parameters (so that the reward is +inf, or
0 · inf), and into a probability whose successor values are >= 0 under the positive rewards
(causal: inf · V, inf · 0; ziebart2008: log inf). A Q of -inf (inf times a negative value) is an
impossible action, NEG, as a -inf reward is: finite by design.
"""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from conftest import pad_to_per_action

S, A, K, T = 6, 3, 3, 3
GAMMA = 0.9
HAS_COMPILER = shutil.which("c++") is not None or shutil.which("g++") is not None


def _arrays():
    """A small MDP with masked actions, two terminal states, one dead end (state 5: no valid
    action, not terminal), positive features and two successors per action."""
    rng = np.random.default_rng(3)
    P = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            nxt = rng.choice(S, size=2, replace=False)
            P[s, a, nxt] = rng.dirichlet(np.ones(2))
    mask = np.ones((S, A), bool)
    mask[0, 2] = mask[2, 1] = False
    mask[5] = False  # a dead end
    P = np.where(mask[..., None], P, 0.0)
    terminal = np.zeros(S, bool)
    terminal[[3, 4]] = True
    initial = np.array([0.5, 0.3, 0.2, 0.0, 0.0, 0.0])
    features = rng.uniform(0.5, 1.5, size=(S, K))
    return dict(transitions=P, initial=initial, features=features, terminal=terminal, action_mask=mask)


def _problem(kind):
    arrays = _arrays()
    dense = mj.TabularMDP(**arrays)
    theta = jnp.asarray([0.3, 0.2, 0.4], dense.transitions.dtype)
    policy = mj.soft_value_iteration(dense, dense.features @ theta, horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), dense, policy, num_trajectories=6)
    if kind == "dense":
        return dense, theta, demos
    sparse = mj.SparseMDP.from_dense(dense)
    return (sparse if kind == "sparse" else pad_to_per_action(sparse)), theta, demos


def _dynamics(mdp):
    return mdp.transitions if isinstance(mdp, mj.TabularMDP) else mdp.probabilities


def _with(mdp, features, dynamics):
    if isinstance(mdp, mj.TabularMDP):
        return mdp.replace(features=features, transitions=dynamics)
    return mdp.replace(features=features, probabilities=dynamics)


def _program(mdp, demos, names=None):
    """``(theta, features, r_extra, dynamics) -> {name: (value, d value / d theta)}`` over the
    public API (``names``: only those), jitted fresh."""
    goal_demos = demos.replace(
        goals=jnp.asarray(np.where(np.asarray(demos.lengths) > 0, np.asarray(demos.states)[:, -1], 0))
    )
    n_states = mdp.num_states
    w = jnp.linspace(0.5, 1.5, n_states)  # a fixed weighting of [S] outputs

    def run(theta, features, r_extra, dynamics):
        m = _with(mdp, features, dynamics)

        def reward(th):
            return (features @ th)[:, None] + r_extra

        def svi(th, **kw):
            return mj.soft_value_iteration(m, reward(th), **kw)

        fns = {
            "log_likelihood": lambda th: mj.log_likelihood(m, reward(th), demos, horizon=T),
            "log_likelihood/ziebart2008": lambda th: mj.log_likelihood(
                m, reward(th), demos, horizon=T, method="ziebart2008"
            ),
            "log_likelihood/shortest_path": lambda th: mj.log_likelihood(
                m, reward(th), demos, horizon=T, boundary="shortest_path"
            ),
            "log_likelihood/goals": lambda th: mj.log_likelihood(
                m, reward(th), goal_demos, horizon=T, boundary="goal", method="ziebart2008"
            ),
            "log_likelihood/infinite": lambda th: mj.log_likelihood(m, reward(th), demos, horizon=None, discount=GAMMA),
            "trajectory_log_probs": lambda th: mj.trajectory_log_probs(m, reward(th), demos, horizon=T).sum(),
            "soft_value_iteration": lambda th: m.initial @ svi(th, horizon=T).v[0],
            "soft_value_iteration/policy": lambda th: jnp.sum(svi(th, horizon=T).policy[0] * w[:, None]),
            "soft_value_iteration/infinite": lambda th: m.initial @ svi(th, horizon=None, discount=GAMMA).v,
            "value_iteration": lambda th: m.initial @ mj.value_iteration(m, reward(th), horizon=T).v[0],
            "state_visitation": lambda th: mj.state_visitation(m, svi(th, horizon=T).policy)[T] @ w,
            "state_action_visitation": lambda th: jnp.sum(
                mj.state_action_visitation(m, svi(th, horizon=T).policy).sum(0) * w[:, None]
            ),
            "discounted_occupancy": lambda th: (
                mj.discounted_occupancy(m, svi(th, horizon=None, discount=GAMMA).policy, discount=GAMMA) @ w
            ),
            "discounted_state_action_occupancy": lambda th: jnp.sum(
                mj.discounted_state_action_occupancy(m, svi(th, horizon=None, discount=GAMMA).policy, discount=GAMMA)
                * w[:, None]
            ),
            "feature_expectations": lambda th: jnp.sum(mj.feature_expectations(m, svi(th, horizon=T).policy)),
            "policy_evaluation": lambda th: mj.policy_evaluation(m, svi(th, horizon=T).policy, reward(th)),
            "expected_value_difference": lambda th: mj.expected_value_difference(
                m, reward(th), reward(jax.lax.stop_gradient(th)) + 0.1, horizon=T
            ),
            "loss_and_grad": lambda th: mj.loss_and_grad(m, demos, th, horizon=T)[0],
            "batched.soft_value_iteration": lambda th: jnp.sum(
                mj.batched.soft_value_iteration(m, jnp.stack([reward(th), 2 * reward(th)]), horizon=T).v[:, 0]
                @ m.initial
            ),
            "batched.state_visitation": lambda th: jnp.sum(
                mj.batched.state_visitation(m, jnp.stack([svi(th, horizon=T).policy] * 2))[:, T] @ w
            ),
            "batched.state_action_visitation": lambda th: jnp.sum(
                mj.batched.state_action_visitation(m, jnp.stack([svi(th, horizon=T).policy] * 2)).sum(1) * w[:, None]
            ),
            "batched.trajectory_log_probs": lambda th: jnp.sum(
                mj.batched.trajectory_log_probs(m, jnp.stack([reward(th), 2 * reward(th)]), demos, horizon=T)
            ),
            "batched.log_likelihood": lambda th: jnp.sum(
                mj.batched.log_likelihood(m, jnp.stack([reward(th), 2 * reward(th)]), demos, horizon=T)
            ),
        }
        return {name: jax.value_and_grad(f)(theta) for name, f in fns.items() if names is None or name in names}

    return jax.jit(run)


def _bad_inputs(mdp, theta, demos, bad):
    """The four injections of ``bad`` at the first demonstrated (s, a), each as the program's
    arguments."""
    s0, a0 = int(demos.states[0, 0]), int(demos.actions[0, 0])
    assert bool(mdp.mask[s0, a0]) and not bool(mdp.terminal_mask[s0])
    features, dynamics = mdp.features, _dynamics(mdp)
    r_extra = jnp.zeros((mdp.num_states, A), features.dtype)
    # a successor slot of (s0, a0) with positive probability
    b0 = int(np.flatnonzero(np.asarray(dynamics[s0, a0]) > 0)[0])
    yield "reward", (theta, features, r_extra.at[s0, a0].set(bad), dynamics)
    yield "features", (theta, features.at[s0, 0].set(bad), r_extra, dynamics)
    yield "params", (theta.at[0].set(bad), features, r_extra, dynamics)
    yield "dynamics", (theta, features, r_extra, dynamics.at[s0, a0, b0].set(bad))


# The dense MDP runs every public function (the kernels do not take dense MDPs). The sparse ones
# run those whose programs differ on sparse dynamics and with the kernels (a sparse MDP's soft
# value iteration runs the policy kernel, the visitation the push kernel; the per-action MDP's
# likelihood runs the value kernels, with goals on [S, G] columns).
SPARSE = (
    "log_likelihood",
    "log_likelihood/ziebart2008",
    "log_likelihood/infinite",
    "soft_value_iteration",
    "soft_value_iteration/policy",
    "state_visitation",
    "batched.state_visitation",
    "batched.log_likelihood",
)
PER_ACTION = (
    "log_likelihood",
    "log_likelihood/goals",
    "trajectory_log_probs",
    "soft_value_iteration",
    "state_visitation",
)


@pytest.mark.parametrize(
    "kind,native",
    [
        ("dense", "on"),
        ("sparse", "on"),
        ("sparse", "off"),
        ("sparse_per_action", "on"),
        ("sparse_per_action", "off"),
    ],
)
def test_nan_and_inf_propagate_under_jit(kind, native, monkeypatch):
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "1" if native == "on" else "0")
    mdp, theta, demos = _problem(kind)
    run = _program(mdp, demos, {"dense": None, "sparse": SPARSE, "sparse_per_action": PER_ACTION}[kind])
    clean = (theta, mdp.features, jnp.zeros((mdp.num_states, A), theta.dtype), _dynamics(mdp))
    if kind != "dense" and HAS_COMPILER:
        # the case runs what it says: the kernels' custom calls are in the program, or not
        assert ("custom_call" in run.lower(*clean).as_text()) == (native == "on")
    out = run(*clean)
    for name, (value, grad) in out.items():
        assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grad))), f"clean inputs: {name}"
    failures = []
    for bad in (np.nan, np.inf):
        for where, args in _bad_inputs(mdp, theta, demos, bad):
            for name, (value, grad) in run(*args).items():
                if where == "reward" and name == "loss_and_grad":
                    continue  # fit's objective reads the reward through the features alone
                if not (np.isnan(float(value)) and np.all(np.isnan(np.asarray(grad)))):
                    failures.append(f"{bad} in {where}: {name} = {float(value)!r}, grad {np.asarray(grad)}")
    assert not failures, "\n".join(failures)
