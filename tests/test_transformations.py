"""Every JAX transformation composes through the engine: a matrix of configurations x
transformations, float64, against central finite differences and against the plain path.

The scalar under test is ``f(θ) = log_likelihood(mdp, features @ θ, demos, ...)`` (and, for the
forward pass, a weighted sum of the state visitation), θ ``[K]``. Every transformation's result is
compared with an independent one:

* ``grad`` (= ``vjp`` of a scalar), ``jvp``, ``linearize``, ``jax.checkpoint``: central
  differences of ``f`` (step 1e-5, error O(h²·f''') ~ 1e-9, rtol 1e-6);
* ``hessian`` (= ``jacfwd(jacrev)``, forward over reverse; ``jvp(grad)`` is one of its columns)
  and ``jacrev(grad)`` (reverse over reverse): central differences of the (already checked)
  ``grad`` (rtol 1e-5: two differencing errors);
* ``vmap`` of ``hessian`` and ``grad`` of a ``vmap``ped mean: the loop of single calls, 1e-10.

``linearize``, ``jax.checkpoint`` and ``jacrev(grad)`` run on the configurations of
``EVERY_TRANSFORMATION``; ``grad``, ``jvp`` and ``hessian`` on all of them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from conftest import pad_to_per_action

# A small deterministic graph with a ring (every state reaches every goal), masked actions,
# stochastic variants below, and two goals; trajectories toward them.
S, A, K, T = 6, 3, 3, 4
_RNG = np.random.default_rng(11)
SUCC = _RNG.integers(0, S, size=(S, A))
SUCC[:, 0] = (np.arange(S) + 1) % S
MASK = np.ones((S, A), bool)
MASK[[1, 4], [2, 1]] = False
FEATURES = -np.abs(_RNG.normal(size=(S, A, K))) - 0.1
THETA = np.array([0.7, 0.4, 1.1])
TERMINAL = np.zeros(S, bool)
TERMINAL[3] = True

# (states, actions, goal): each path follows SUCC and ends at its goal
TRAJ = [
    ([0, 1, 2, 3], [0, 0, 0], 3),
    ([1, 2, 3], [0, 0], 3),
    ([4, 5, 0], [0, 0], 0),
    ([5, 0, 1], [0, 0], 1),
    ([2, 3], [0], 3),
]


def _paths():
    out = []
    for states, actions, goal in TRAJ:
        for s, a, s1 in zip(states[:-1], actions, states[1:]):
            assert SUCC[s, a] == s1 and MASK[s, a]
        out.append((states, actions, goal))
    return out


def _sparse(stochastic=False, terminal=False):
    if stochastic:
        succ = np.stack([SUCC, (SUCC + 2) % S], axis=-1)
        prob = np.broadcast_to(np.array([0.8, 0.2]), (S, A, 2))
    else:
        succ, prob = SUCC[..., None], np.ones((S, A, 1))
    return mj.SparseMDP(
        jnp.asarray(succ),
        jnp.asarray(prob),
        jnp.full(S, 1 / S),
        action_mask=MASK,
        features=jnp.asarray(FEATURES),
        terminal=TERMINAL if terminal else None,
    )


def _dense(stochastic=False, terminal=False):
    sp = _sparse(stochastic, terminal)
    P = np.zeros((S, A, S))
    for b in range(sp.successors.shape[-1]):
        np.add.at(
            P,
            (np.arange(S)[:, None], np.arange(A)[None], np.asarray(sp.successors)[..., b]),
            np.asarray(sp.probabilities)[..., b],
        )
    P = np.where(MASK[..., None], P, 0.0)
    return mj.TabularMDP(
        jnp.asarray(P),
        jnp.full(S, 1 / S),
        action_mask=MASK,
        features=jnp.asarray(FEATURES),
        terminal=TERMINAL if terminal else None,
    )


def _demos(goals=False, only_goal=None):
    paths = [p for p in _paths() if only_goal is None or p[2] == only_goal]
    return mj.Demonstrations(
        [p[0] for p in paths], [p[1] for p in paths], **({"goals": [p[2] for p in paths]} if goals else {})
    )


# name -> (mdp factory, demos factory, log_likelihood options)
CONFIGS = {
    "dense": (lambda: _dense(stochastic=True), _demos, dict(horizon=T, discount=0.9, checkpoint_every=2)),
    "sparse": (lambda: _sparse(stochastic=True), _demos, dict(horizon=T)),
    "ziebart2008": (lambda: _sparse(), _demos, dict(horizon=T, method="ziebart2008")),
    "infinite": (lambda: _dense(stochastic=True), _demos, dict(horizon=None, discount=0.8, tol=1e-12)),
    "goal": (lambda: _sparse(terminal=True), lambda: _demos(only_goal=3), dict(horizon=T, boundary="goal")),
    "maxentpp": (
        lambda: _sparse(terminal=True),
        lambda: _demos(only_goal=3),
        dict(horizon=T, boundary="shortest_path"),
    ),
    "rhip": (
        lambda: _sparse(terminal=True),
        lambda: _demos(only_goal=3),
        dict(horizon=2, boundary="shortest_path", receding=True),
    ),
    "goals": (lambda: _sparse(), lambda: _demos(goals=True), dict(horizon=T, boundary="goal", goal_batch_size=None)),
    "goals_rhip": (
        lambda: _sparse(),
        lambda: _demos(goals=True),
        dict(horizon=2, boundary="shortest_path", receding=True, goal_batch_size=1),
    ),
}


def _problem(name, per_action=False):
    """f(θ) of configuration ``name``; ``per_action``: on the MDP padded with unreachable states
    to the size whose backups run per action (``conftest.pad_to_per_action``), rematerialised
    every step: the same f."""
    make_mdp, make_demos, opts = CONFIGS[name]
    mdp, demos = make_mdp(), make_demos()
    if per_action:
        # and each step checkpointed on its own, what "auto" picks for such MDPs past 16 steps
        mdp, opts = pad_to_per_action(mdp), dict(opts, checkpoint_every=1)

    def f(theta):
        return mj.log_likelihood(mdp, mdp.features @ theta, demos, **opts)

    return f


def _fd(f, x, h=1e-5):
    """Central differences of ``f`` (scalar or array output) at ``x`` ``[K]``: ``[..., K]``."""
    cols = []
    for k in range(x.shape[0]):
        e = np.zeros_like(x)
        e[k] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def close(a, b, rtol, atol=1e-9):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol)


# The per-action layout (the MDP padded to its size) through every transformation, on the
# configurations whose code differs in it: the log-space offset of one successor per action (ziebart2008), goal chunks on batch
# planes (goals), the receding first-step policy (rhip). test_planning checks its backup against
# the planes' for dense and sparse MDPs, both methods, one and several successors.
PER_ACTION_CONFIGS = ["goals", "rhip", "ziebart2008"]


# linearize, grad of a checkpointed f and reverse over reverse (jacrev of grad) reuse the
# machinery of jvp, grad and hessian (partial evaluation, transposition) on code that differs
# between layouts, not between boundaries or methods: they run on both layouts of a dense and a
# sparse MDP and on every per-action configuration (the kernels' path); the other
# configurations check grad, jvp and hessian.
EVERY_TRANSFORMATION = {"dense", "sparse"} | {f"{c}-per_action" for c in PER_ACTION_CONFIGS}


@pytest.fixture(params=sorted(CONFIGS) + [f"{c}-per_action" for c in PER_ACTION_CONFIGS])
def problem(request, x64):
    """(f, f of the same configuration on its unpadded MDP or None, whether every transformation
    runs on it)."""
    name, _, layout = request.param.partition("-")
    return (
        _problem(name, per_action=bool(layout)),
        (_problem(name) if layout else None),
        request.param in EVERY_TRANSFORMATION,
    )


def test_first_and_second_order(problem):
    """grad, jvp, linearize and grad of a checkpointed f against central differences of f;
    hessian (jacfwd of grad) and jacrev(grad) against central differences of the checked grad.
    Compiling dominates here, so every transformation, and f and grad at the differencing points
    (lax.map: one copy of each in the program), is in one jitted program: one compile."""
    f, unpadded, every = problem
    x = jnp.asarray(THETA)
    t = jnp.array([0.3, -0.5, 0.2])
    h = 1e-5
    points = jnp.concatenate([x + h * jnp.eye(3), x - h * jnp.eye(3)])  # [2K, K]

    @jax.jit
    def everything(x, t):
        y, dy = jax.jvp(f, (x,), (t,))
        out = dict(
            f_at=jax.lax.map(f, points),
            grad_at=jax.lax.map(jax.grad(f), points),
            f=f(x),
            g=jax.grad(f)(x),
            y=y,
            dy=dy,
            H=jax.hessian(f)(x),
        )
        if every:
            out.update(lin=jax.linearize(f, x)[1](t), ckpt=jax.grad(jax.checkpoint(f))(x), J=jax.jacrev(jax.grad(f))(x))
        return out

    r = everything(x, t)
    fd = (r["f_at"][:3] - r["f_at"][3:]) / (2 * h)  # [K]
    fd_grad = ((r["grad_at"][:3] - r["grad_at"][3:]) / (2 * h)).T  # [K, K], column k: d grad / dθ_k
    close(r["g"], fd, 1e-6)
    close(r["y"], r["f"], 1e-12)
    close(r["dy"], fd @ np.asarray(t), 1e-6)
    close(r["H"], fd_grad, 1e-5, atol=1e-8)
    if every:
        close(r["lin"], r["dy"], 1e-10)
        close(r["ckpt"], r["g"], 1e-10)
        close(r["J"], r["H"], 1e-10)
    if unpadded is not None:  # the padding's unreachable states change nothing: f64 rounding
        close(r["f"], jax.jit(unpadded)(x), 1e-12)


def _fd_in_one_program(fun, x, h=1e-5):
    """Central differences of ``fun`` at ``x`` [K] as a traced expression, to go inside a jitted
    program with the transformations it checks (one compile): ``[..., K]``. ``lax.map``: one
    copy of ``fun`` in the program for all 2K points."""
    K = x.shape[0]
    vals = jax.lax.map(fun, jnp.concatenate([x + h * jnp.eye(K), x - h * jnp.eye(K)]))
    return jnp.moveaxis((vals[:K] - vals[K:]) / (2 * h), 0, -1)


@pytest.mark.parametrize("name", ["maxentpp", "goals", "goals-per_action"])
def test_vmap_of_hessian_and_grad_of_vmapped_mean(name, x64):
    """vmap(hessian) equals the loop of hessians; grad of a vmapped mean equals the mean of grads.
    The loop is lax.map (a sequential scan: no batching rule involved); all in one program."""
    name, _, layout = name.partition("-")
    f = _problem(name, per_action=bool(layout))
    xs = jnp.asarray(THETA) * jnp.array([[1.0], [0.5], [1.5]])

    @jax.jit
    def both(xs):
        return dict(
            H=jax.vmap(jax.hessian(f))(xs),
            H_loop=jax.lax.map(jax.hessian(f), xs),
            g=jax.grad(lambda xs: jnp.mean(jax.vmap(f)(xs)))(xs),
            g_loop=jax.lax.map(jax.grad(f), xs) / xs.shape[0],
        )

    r = both(xs)
    close(r["H"], r["H_loop"], 1e-10, atol=1e-12)
    close(r["g"], r["g_loop"], 1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_planning_and_visitation_compose(kind, x64):
    """soft_value_iteration -> state_visitation / state_action_visitation: jvp and hessian of a
    weighted visitation against differences; vmap of its jvp against the loop (lax.map)."""
    mdp = _dense(stochastic=True) if kind == "dense" else _sparse(stochastic=True)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(T + 1, S)))

    def f(theta):
        pol = mj.soft_value_iteration(mdp, jnp.asarray(FEATURES) @ theta, horizon=T).policy
        d = mj.state_visitation(mdp, pol)
        dsa = mj.state_action_visitation(mdp, pol)
        return jnp.sum(w * d) + jnp.sum(dsa[..., 0])

    x = jnp.asarray(THETA)
    t = jnp.array([0.3, -0.5, 0.2])
    xs = x * jnp.array([[1.0], [0.5]])
    jvp = lambda y: jax.jvp(f, (y,), (t,))[1]  # noqa: E731

    @jax.jit
    def everything(x):
        return dict(
            fd=_fd_in_one_program(f, x),
            fd_grad=_fd_in_one_program(jax.grad(f), x),
            dy=jvp(x),
            H=jax.hessian(f)(x),
            tangents=jax.vmap(jvp)(xs),
            tangents_loop=jax.lax.map(jvp, xs),
        )

    r = everything(x)
    close(r["dy"], r["fd"] @ np.asarray(t), 1e-6)
    close(r["H"], r["fd_grad"], 1e-5, atol=1e-8)
    close(r["tangents"], r["tangents_loop"], 1e-10, atol=1e-12)


def test_discounted_occupancy_composes(x64):
    mdp = _dense(stochastic=True)

    def f(theta):
        sv = mj.soft_value_iteration(mdp, jnp.asarray(FEATURES) @ theta, horizon=None, discount=0.8, tol=1e-12)
        return jnp.sum(mj.discounted_state_action_occupancy(mdp, sv.policy, discount=0.8)[:, 1])

    x = jnp.asarray(THETA)
    r = jax.jit(lambda x: (jax.hessian(f)(x), _fd_in_one_program(jax.grad(f), x)))(x)
    close(r[0], r[1], 1e-5, atol=1e-8)
