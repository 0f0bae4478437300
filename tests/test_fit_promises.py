"""What fit's documentation promises: any optax optimizer, a loss whose gradient is
the one followed, an inert bias that stays put, restarts that say when they disagree.

References are independent of fit's loop: a plain optax loop (the optax docs' L-BFGS loop with
``optax.value_and_grad_from_state``), central finite differences of the reported loss.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from conftest import random_dense

T = 3


@pytest.fixture(scope="module")
def small():
    """5 states, 2 actions, stochastic; with and without terminal states."""
    out = {}
    for term in (False, True):
        rng = np.random.default_rng(1)
        arrays = random_dense(rng, 5, 2, num_features=3, terminal=term)
        out[term] = arrays
    return out


def _problem(arrays, discount):
    mdp = mj.TabularMDP(**arrays)
    pol = mj.soft_value_iteration(mdp, mdp.features @ np.array([1.0, -0.5, 0.3]), horizon=T, discount=discount).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=30)
    return mdp, pol, demos


# ---------------------------------------------------------------------------------------------
# 1. optax.lbfgs() (GradientTransformationExtraArgs) inside the compiled loop


def test_lbfgs_equals_the_optax_docs_loop(x64, small):
    mdp, _, demos = _problem(small[False], 1.0)
    l2 = 0.01

    def f(theta):  # the loss, written with the public log-likelihood
        ll = mj.log_likelihood(mdp, mdp.features @ theta, demos, horizon=T)
        return -ll + 0.5 * l2 * jnp.sum(theta**2)

    opt = optax.lbfgs()
    params = jnp.zeros(3)
    state = opt.init(params)
    value_and_grad = optax.value_and_grad_from_state(f)

    @jax.jit  # one compile; the line search's while loop would retrace f on every eager call
    def step(params, state):
        value, grad = value_and_grad(params, state=state)
        updates, state = opt.update(grad, state, params, value=value, grad=grad, value_fn=f)
        return optax.apply_updates(params, updates), state, value

    losses = []
    for _ in range(8):
        params, state, value = step(params, state)
        losses.append(float(value))
    res = mj.fit(mdp, demos, horizon=T, l2=l2, optimizer=optax.lbfgs(), steps=8)
    np.testing.assert_allclose(res.params, params, atol=1e-8)
    np.testing.assert_allclose(res.history.loss, losses, atol=1e-10)
    assert bool(np.all(res.history.finite))
    assert losses[-1] < losses[0] - 1e-3


def test_lbfgs_on_feature_matching(small):
    mdp, pol, demos = _problem(small[False], 1.0)
    res = mj.fit(mdp, demos, horizon=T, optimizer=optax.lbfgs(), steps=2)  # raised TypeError
    assert bool(np.all(res.history.finite))
    # the expert's own decision counts [T, S, A] (a sampled occupancy may lie outside the
    # achievable set, where the dual is unbounded below): the dual's minimum is the expert's θ
    om = mj.state_action_visitation(mdp, pol)
    res = mj.fit(mdp, om, horizon=T, gradient="feature_matching", optimizer=optax.lbfgs(), steps=15)
    assert bool(np.all(res.history.finite))
    np.testing.assert_allclose(res.params, [1.0, -0.5, 0.3], atol=1e-3)


# ---------------------------------------------------------------------------------------------
# 2. The reported loss is the objective whose gradient is returned


def _forms(mdp, pol, demos, discount):
    occ = dict(horizon=T, discount=discount)
    return {
        "trajectories": demos,
        "[S]": mj.demonstration_occupancy(mdp, demos, **occ),
        "[S, A]": mj.demonstration_occupancy(mdp, demos, kind="state_action", **occ),
        "[T + 1, S]": mj.state_visitation(mdp, pol),
        "[T, S, A]": mj.state_action_visitation(mdp, pol),
    }


def test_loss_and_grad_is_the_gradient_of_its_loss(x64, small):
    """Every gradient= mode and input form, on an MDP with terminal states (paths stop early,
    absorbed states keep counting in a state occupancy) and γ < 1."""
    discount = 0.9
    mdp, pol, demos = _problem(small[True], discount)
    theta = jnp.asarray([0.2, 0.1, -0.4])
    eps = 1e-6
    cases = [("trajectories", "likelihood")] + [(k, "feature_matching") for k in _forms(mdp, pol, demos, discount)]
    forms = _forms(mdp, pol, demos, discount)
    for form, gradient in cases:
        kw = dict(horizon=T, discount=discount, gradient=gradient, l2=0.1)

        def loss(th):
            return float(mj.loss_and_grad(mdp, forms[form], jnp.asarray(th), **kw)[0])

        _, g = mj.loss_and_grad(mdp, forms[form], theta, **kw)
        fd = [(loss(theta + eps * e) - loss(theta - eps * e)) / (2 * eps) for e in np.eye(3)]
        np.testing.assert_allclose(g, fd, atol=1e-7, err_msg=f"{form}, {gradient}")


def test_infinite_horizon_state_occupancy_gradient(x64, small):
    discount = 0.8
    mdp = mj.TabularMDP(**small[True])
    pi = mj.soft_value_iteration(mdp, mdp.features @ np.array([1.0, -0.5, 0.3]), horizon=None, discount=discount).policy
    om = mj.discounted_occupancy(mdp, pi, discount=discount)
    kw = dict(horizon=None, discount=discount, gradient="feature_matching", tol=1e-12)
    theta = jnp.asarray([0.2, 0.1, -0.4])
    _, g = mj.loss_and_grad(mdp, om, theta, **kw)
    eps = 1e-5

    def loss(th):
        return float(mj.loss_and_grad(mdp, om, jnp.asarray(th), **kw)[0])

    fd = [(loss(theta + eps * e) - loss(theta - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, atol=1e-6)


def test_imitations_update_is_not_a_gradient(x64, small):
    """Why the [S] form plans with the final state's reward: imitation's direction (T + 1
    expected rows under the T-decision policy) has a non-symmetric Jacobian, so no loss has it as
    gradient (tests/reference.py writes imitation's equations out)."""
    import reference as ref

    arrays = small[False]
    P, F = arrays["transitions"], arrays["features"]
    mdp, _, demos = _problem(arrays, 1.0)
    om = np.asarray(mj.demonstration_occupancy(mdp, demos, horizon=T))

    def direction(theta):
        _, _, pi = ref.imitation_partition(P, F @ theta, T, 1.0)
        _, dcum = ref.imitation_occupancy(P, arrays["initial"], pi, 1.0)
        return F.T @ (dcum - om)

    eps = 1e-6
    J = np.stack([(direction(e * eps) - direction(-e * eps)) / (2 * eps) for e in np.eye(3)])
    assert np.abs(J - J.T).max() > 1e-3


def test_logged_loss_falls_under_sgd_on_an_occupancy():
    """The issue's example: 5 states, identity features, an occupancy of horizon 2."""
    rng = np.random.default_rng(0)
    arrays = random_dense(rng, 5, 2, num_features=5)
    arrays["features"] = np.eye(5)
    mdp = mj.TabularMDP(**arrays)
    om = mj.state_visitation(mdp, mj.soft_value_iteration(mdp, jnp.arange(5.0), horizon=2).policy).sum(0)
    res = mj.fit(mdp, om, horizon=2, gradient="feature_matching", optimizer=optax.sgd(0.5), steps=50)
    loss = np.asarray(res.history.loss)
    assert np.all(np.diff(loss) <= 1e-6) and loss[-1] < loss[0] - 5e-3


# ---------------------------------------------------------------------------------------------
# 3. An inert bias does not move, under any optimizer


def test_inert_bias_stays_at_its_start_under_adam():
    rng = np.random.default_rng(0)
    arrays = random_dense(rng, 5, 2, num_features=5)
    arrays["features"] = np.eye(5)
    mdp = mj.TabularMDP(**arrays)  # no terminal state: a constant shift changes nothing
    om = mj.state_visitation(mdp, mj.soft_value_iteration(mdp, jnp.arange(5.0), horizon=2).policy).sum(0)
    model = mj.linear_reward(bias=True)
    res = mj.fit(
        mdp, om, horizon=2, gradient="feature_matching", reward_model=model, learning_rate=1e-2, steps=1000
    )  # the call: the bias went to -5.56
    assert float(res.params[1]) == 0.0
    pol = mj.soft_value_iteration(mdp, jnp.arange(5.0), horizon=2).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, pol, num_trajectories=20)
    for gradient in ("likelihood", "feature_matching"):
        res = mj.fit(mdp, demos, horizon=2, gradient=gradient, reward_model=model, learning_rate=1e-2, steps=1000)
        assert float(res.params[1]) == 0.0, gradient
        assert (
            float(mj.loss_and_grad(mdp, demos, res.params, horizon=2, gradient=gradient, reward_model=model)[1][1])
            == 0.0
        )
    # its L2 term is still its gradient
    _, (_, gb) = mj.loss_and_grad(mdp, demos, (jnp.zeros(5), jnp.asarray(2.0)), horizon=2, reward_model=model, l2=0.5)
    assert float(gb) == pytest.approx(1.0)


def test_bias_that_matters_still_moves(small):
    mdp, _, demos = _problem(small[True], 1.0)  # terminal states: paths stop early
    model = mj.linear_reward(bias=True)
    _, (_, gb) = mj.loss_and_grad(mdp, demos, model.init(None, mdp.features), horizon=T, reward_model=model)
    assert abs(float(gb)) > 1e-3
    res = mj.fit(mdp, demos, horizon=T, reward_model=model, learning_rate=0.05, steps=20)
    assert float(res.params[1]) != 0.0


# ---------------------------------------------------------------------------------------------
# 5. Restarts report their spread and warn when they disagree


def test_restarts_spread_and_warning(small):
    mdp, _, demos = _problem(small[False], 1.0)
    # not converged after 2 small steps: the starts disagree
    with pytest.warns(mj.RestartsWarning, match="different objectives"):
        res = mj.fit(mdp, demos, horizon=T, restarts=3, restart_scale=2.0, steps=2, learning_rate=0.01)
    R = res.restarts
    loss = np.asarray(R.loss)
    assert float(R.spread) == pytest.approx(loss.max() - loss.min())
    assert R[:6] == (R.starts, R.params, R.history, R.loss, R.log_likelihood, R.best)
    # starts that agree (here: the same start thrice) give spread 0 and no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", mj.RestartsWarning)
        res = mj.fit(mdp, demos, horizon=T, restarts=3, restart_scale=0.0, steps=2, learning_rate=0.01)
    assert float(res.restarts.spread) == 0.0
    assert issubclass(mj.RestartsWarning, UserWarning)
