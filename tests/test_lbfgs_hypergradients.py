"""Hypergradients through ``fit(..., optimizer=optax.lbfgs())``: implicit differentiation at the
optimum (``fit``'s ``implicit=None`` picks it for an optimizer whose update runs a while_loop),
in reverse and forward mode, against central finite differences of the same function in float64.

The reference differentiates the converged optimum: L-BFGS takes the gradient norm of this
2-parameter problem to ~1e-16 in 30 steps, so f(x ± h) carry an optimisation error far below
the truncation h²·f'''/6 ~ 1e-11 (h = 1e-5) and the rounding eps·|f|/h ~ 1e-10 of the difference,
against derivatives of order 1e-2 to 1e-1: rtol 1e-6.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from conftest import random_dense

T, STEPS, H = 3, 30, 1e-5


@pytest.fixture(scope="module")
def heldout_ll():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        mdp = mj.TabularMDP(**random_dense(rng, 4, 2, num_features=2))
        pol = mj.soft_value_iteration(mdp, mdp.features @ jnp.array([1.0, -0.7]), horizon=T).policy
        train = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=15)
        held = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, pol, num_trajectories=15)

        @jax.jit
        def f(l2, tau):
            res = mj.fit(
                mdp,
                train,
                horizon=T,
                l2=l2,
                optimizer=optax.lbfgs(),
                steps=STEPS,
                reward_model=lambda p, x: x @ p / tau,
                params=jnp.zeros(2),
            )
            return mj.log_likelihood(mdp, res.reward, held, horizon=T), res.history.grad_norm[-1]

        yield f


ARGS = (0.1, 1.5)  # l2, temperature


def _central(f, i):
    up, down = list(ARGS), list(ARGS)
    up[i] += H
    down[i] -= H
    return (float(f(*up)[0]) - float(f(*down)[0])) / (2 * H)


def test_reverse_and_forward_mode_through_lbfgs_match_finite_differences(heldout_ll, x64):
    f = heldout_ll
    assert float(f(*ARGS)[1]) < 1e-10  # converged: the implicit derivative is the optimum's
    want = [_central(f, i) for i in range(2)]
    grads = jax.grad(lambda a, b: f(a, b)[0], argnums=(0, 1))(*ARGS)
    np.testing.assert_allclose(np.asarray(grads, np.float64), want, rtol=1e-6)
    assert all(abs(w) > 1e-3 for w in want)  # both hyperparameters matter
    _, d = jax.jvp(lambda a, b: f(a, b)[0], ARGS, (0.7, -0.3))
    np.testing.assert_allclose(float(d), 0.7 * want[0] - 0.3 * want[1], rtol=1e-6)


def test_implicit_must_be_a_bool_or_none():
    mdp = mj.TabularMDP(**random_dense(np.random.default_rng(0), 3, 2))
    demos = mj.Demonstrations([[0, 1]], [[0]])
    with pytest.raises(ValueError, match="implicit must be None, True or False"):
        mj.fit(mdp, demos, horizon=1, implicit="yes")
