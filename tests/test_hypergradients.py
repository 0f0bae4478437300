"""Hyperparameter gradients through ``fit``: ``jax.grad`` / ``jax.jvp`` of a held-out
log-likelihood with respect to ``l2``, the learning rate, a temperature and the initial
parameters, with optax's Adam (``fit``'s default) and SGD, in float64.

Reference: central differences of the same function, ``(f(x + h) - f(x - h)) / 2h`` with h = 1e-5:
truncation h²·f'''/6 ~ 1e-11 and rounding eps·|f| / h ~ 1e-10 for |f| ~ 2, against derivatives of
order 1e-2 to 1: rtol 1e-6 (atol 1e-9 for the smallest components).

Each function is one jitted program (fit traced inside it), so the finite differences reuse one
compilation and ``grad`` / ``jvp`` add one each. A tiny stochastic MDP, 8 optimisation steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from conftest import random_dense

T, STEPS, H = 3, 8, 1e-5


@pytest.fixture(scope="module")
def problem():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        mdp = mj.TabularMDP(**random_dense(rng, 4, 2, num_features=2))
        theta = jnp.array([1.0, -0.7])
        pol = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T).policy
        train = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=15)
        held = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, pol, num_trajectories=15)

        def heldout(reward):
            return mj.log_likelihood(mdp, reward, held, horizon=T)

        @jax.jit
        def adam(l2, lr, p0):
            res = mj.fit(mdp, train, horizon=T, l2=l2, learning_rate=lr, params=p0, steps=STEPS)
            return heldout(res.reward)

        @jax.jit
        def sgd(l2, lr, p0):
            res = mj.fit(mdp, train, horizon=T, l2=l2, optimizer=optax.sgd(lr), params=p0, steps=STEPS)
            return heldout(res.reward)

        @jax.jit
        def tempered(tau):
            # sweep's temperature: the reward that plans and scores is apply(params) / tau
            res = mj.fit(
                mdp,
                train,
                horizon=T,
                reward_model=lambda p, f: f @ p / tau,
                params=jnp.zeros(2),
                learning_rate=0.2,
                steps=STEPS,
            )
            return heldout(mdp.features @ res.params / tau)

        yield dict(adam=adam, sgd=sgd, tempered=tempered)


def _central(f, args, i, e):
    """Central difference of ``f(*args)`` along ``e`` in argument ``i``."""
    up = list(args)
    down = list(args)
    up[i] = args[i] + H * e
    down[i] = args[i] - H * e
    return (float(f(*up)) - float(f(*down))) / (2 * H)


def _fd_grad(f, args):
    out = []
    for i, a in enumerate(args):
        a = jnp.asarray(a)
        if a.ndim == 0:
            out.append(_central(f, args, i, 1.0))
        else:
            out.append(np.array([_central(f, args, i, e) for e in np.eye(a.shape[0])]))
    return out


ARGS = (0.1, 0.05, (0.3, -0.2))  # l2, learning rate, initial params


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_grad_wrt_l2_learning_rate_and_initial_params(problem, optimizer):
    f = problem[optimizer]
    args = (jnp.asarray(ARGS[0]), jnp.asarray(ARGS[1] if optimizer == "adam" else 0.5), jnp.asarray(ARGS[2]))
    grads = jax.grad(f, argnums=(0, 1, 2))(*args)
    for g, want in zip(grads, _fd_grad(f, args)):
        np.testing.assert_allclose(np.asarray(g), want, rtol=1e-6, atol=1e-9)
    assert all(np.all(np.asarray(g) != 0) for g in grads)  # every hyperparameter matters


def test_jvp_along_a_direction_of_all_hyperparameters(problem):
    f = problem["adam"]
    args = tuple(jnp.asarray(a) for a in ARGS)
    tangents = (jnp.asarray(0.7), jnp.asarray(-0.3), jnp.asarray([0.4, 1.1]))
    _, d = jax.jvp(f, args, tangents)

    def along(t):
        return f(*(a + t * v for a, v in zip(args, tangents)))

    want = (float(along(H)) - float(along(-H))) / (2 * H)
    np.testing.assert_allclose(float(d), want, rtol=1e-6)


def test_grad_wrt_temperature(problem):
    f = problem["tempered"]
    tau = jnp.asarray(1.5)
    g = jax.grad(f)(tau)
    np.testing.assert_allclose(float(g), _central(f, (tau,), 0, 1.0), rtol=1e-6)
    assert float(g) != 0
