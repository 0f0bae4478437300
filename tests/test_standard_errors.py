"""``standard_errors``: the inverse observed information of the total log-likelihood.

Checked against independent references, in float64:

* a finite-difference Hessian of ``N · log_likelihood - N · l2/2 |θ|²`` computed with the public
  ``mj.log_likelihood`` (four-point central differences, step 1e-4: truncation O(h²·f'''') ~ 1e-8
  and rounding ~ eps·|f| / h² ~ 1e-7 of entries of order 10-100, so 1e-4 relative on the
  standard errors holds with room), for a dense, a sparse, a goal-conditioned and a pytree
  (weights and bias) model;
* coverage: 400 simulated data sets from a known linear reward, each fitted by Newton's method
  to its maximum-likelihood estimate; the 95% Wald intervals must cover the true weights in
  91-98.5% of them (binomial s.d. at p = 0.95 and 400 sets is 1.1%: the band is -3.7 / +3.2 s.d.;
  s.e. 20% too small gives ~89%, 20% too large ~98.6%, and a forgotten factor N gives ~0% or
  100%);
* the ValueError of a singular information names the parameters / feature columns.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import maxent_jax as mj
from maxent_jax import _inference
from maxent_jax._likelihood_core import prepare as _prepare
from conftest import random_dense

T = 4


def _sampled(mdp, theta, n, seed, horizon=T):
    pol = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=horizon).policy
    return mj.sample_demonstrations(jax.random.PRNGKey(seed), mdp, pol, num_trajectories=n)


def _fd_hessian(f, x, h=1e-4):
    """Four-point central differences of the scalar ``f`` at ``x`` ``[P]``: ``[P, P]``."""
    P = x.shape[0]
    H = np.zeros((P, P))
    E = np.eye(P) * h
    for i in range(P):
        for j in range(i, P):
            H[i, j] = H[j, i] = (f(x + E[i] + E[j]) - f(x + E[i] - E[j]) - f(x - E[i] + E[j]) + f(x - E[i] - E[j])) / (
                4 * h * h
            )
    return H


def _dense_case():
    rng = np.random.default_rng(0)
    mdp = mj.TabularMDP(**random_dense(rng, 5, 3, num_features=3))
    theta = jnp.array([0.8, -0.5, 0.3])
    return mdp, _sampled(mdp, theta, 40, 1), theta, {}


def _sparse_case():
    rng = np.random.default_rng(1)
    mdp = mj.SparseMDP.from_dense(
        mj.TabularMDP(**random_dense(rng, 6, 3, num_successors=2, num_features=3, masked=True))
    )
    theta = jnp.array([-0.4, 0.9, 0.2])
    return mdp, _sampled(mdp, theta, 40, 2), theta, dict(discount=0.9, checkpoint_every=None)


def _goal_case():
    """A deterministic graph with a ring (every state reaches every goal), trajectories toward
    their own goals (``Demonstrations(goals=)``, ``boundary="goal"``)."""
    S, A = 6, 3
    rng = np.random.default_rng(2)
    succ = rng.integers(0, S, size=(S, A))
    succ[:, 0] = (np.arange(S) + 1) % S
    feats = -np.abs(rng.normal(size=(S, A, 3))) - 0.1
    mdp = mj.SparseMDP(
        jnp.asarray(succ[..., None]), jnp.ones((S, A, 1)), jnp.full(S, 1 / S), features=jnp.asarray(feats)
    )
    paths, goals = [], []
    for s0, goal, acts in [
        (0, 3, [0, 0, 0]),
        (1, 3, [0, 0]),
        (4, 0, [0, 0]),
        (5, 1, [0, 0]),
        (2, 3, [0]),
        (0, 2, [0, 0]),
        (3, 5, [0, 0]),
        (2, 5, [0, 0, 0]),
    ]:
        states = [s0]
        for a in acts:
            states.append(int(succ[states[-1], a]))
        assert states[-1] == goal
        paths.append((states, acts))
        goals.append(goal)
    # a few trips that take the other actions where they lead to the goal faster
    for s in range(S):
        for a in (1, 2):
            nxt = int(succ[s, a])
            if nxt != s:
                paths.append(([s, nxt], [a]))
                goals.append(nxt)
    demos = mj.Demonstrations([p[0] for p in paths], [p[1] for p in paths], goals=goals)
    opts = dict(boundary="goal", goal_batch_size=None, checkpoint_every=None)
    return mdp, demos, jnp.array([0.7, 0.4, 1.1]), opts


CASES = {"dense": _dense_case, "sparse": _sparse_case, "goals": _goal_case}


@pytest.mark.parametrize("name,l2", [("dense", 0.0), ("dense", 0.05), ("sparse", 0.0), ("goals", 0.0)])
def test_matches_finite_difference_hessian(name, l2, x64):
    mdp, demos, theta, opts = CASES[name]()
    N = demos.num_trajectories

    def total(x):  # the public log-likelihood, an independent path to the same number
        ll = mj.log_likelihood(mdp, mdp.features @ jnp.asarray(x), demos, horizon=T, **opts)
        return float(N * ll - N * 0.5 * l2 * np.sum(x**2))

    x = np.asarray(theta, np.float64)
    H = _fd_hessian(total, x)
    se_fd = np.sqrt(np.diag(np.linalg.inv(-H)))
    se = mj.standard_errors(mdp, demos, theta, horizon=T, l2=l2, **opts)
    assert se.shape == theta.shape and se.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(se), se_fd, rtol=1e-4)


def test_pytree_params_with_bias_match_finite_differences(x64):
    """``linear_reward(bias=True)``: params ``(w [K], b [])`` in, the same structure out. The bias
    is identified through terminal states (a constant shift changes when paths stop)."""
    rng = np.random.default_rng(3)
    mdp = mj.TabularMDP(**random_dense(rng, 6, 2, num_features=2, terminal=True))
    w, b = jnp.array([0.6, -0.9]), jnp.array(0.4)
    pol = mj.soft_value_iteration(mdp, mdp.features @ w + b, horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(4), mdp, pol, num_trajectories=60)
    model = mj.linear_reward(bias=True)
    N = demos.num_trajectories

    def total(x):
        ll = mj.log_likelihood(mdp, mdp.features @ jnp.asarray(x[:2]) + x[2], demos, horizon=T)
        return float(N * ll)

    H = _fd_hessian(total, np.array([0.6, -0.9, 0.4]))
    se_fd = np.sqrt(np.diag(np.linalg.inv(-H)))
    se = mj.standard_errors(mdp, demos, (w, b), horizon=T, reward_model=model, checkpoint_every=None)
    assert isinstance(se, tuple) and se[0].shape == (2,) and se[1].shape == ()
    np.testing.assert_allclose(np.asarray(ravel_pytree(se)[0]), se_fd, rtol=1e-4)


# ---------------------------------------------------------------------- coverage
S_COV, A_COV, N_COV, M_COV = 4, 3, 100, 400
THETA_COV = np.array([1.0, -0.8])
_COV_STATIC = dict(
    apply_fn=mj._linear.linear_apply,
    horizon=T,
    method="causal",
    boundary="fixed",
    tol=1e-6,
    max_iterations=10_000,
    ll_opts=(("checkpoint_every", None),),
)


@jax.jit
@jax.vmap
def _newton_fits(mdp, demos):
    """Per data set (vmapped): the maximum-likelihood θ by 12 Newton steps from 0 (the causal
    log-likelihood of a linear reward is concave), its information and gradient there."""
    args = (mdp, demos, None, 0.0, 1.0)

    def grad(th):
        return jax.grad(lambda t: _inference.total_log_likelihood(t, *args, **_COV_STATIC)[0])(th)

    def step(th, _):
        info = _inference.information(th, *args, **_COV_STATIC)[0]
        return th + jnp.linalg.solve(info, grad(th)), None

    th, _ = jax.lax.scan(step, jnp.zeros(THETA_COV.shape[0]), None, length=12)
    return th, _inference.information(th, *args, **_COV_STATIC)[0], grad(th)


def test_wald_intervals_cover_the_true_weights(x64):
    rng = np.random.default_rng(5)
    mdp = mj.TabularMDP(**random_dense(rng, S_COV, A_COV, num_features=2))
    # N·M i.i.d. trajectories split into M data sets of N: the same as M calls with M keys
    big = _prepare(mdp, _sampled(mdp, jnp.asarray(THETA_COV), N_COV * M_COV, 6), T)
    sets = jax.tree_util.tree_map(lambda x: x.reshape((M_COV, N_COV) + x.shape[1:]), big)
    mdps = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (M_COV,) + x.shape), mdp)
    theta, info, grad = (np.asarray(a) for a in _newton_fits(mdps, sets))
    assert np.max(np.abs(grad)) < 1e-8  # every fit is at its maximum
    se = np.sqrt(np.diagonal(np.linalg.inv(info), axis1=1, axis2=2))
    # the public function on a few data sets gives the same numbers
    for m in range(3):
        d = jax.tree_util.tree_map(lambda x: x[m], sets)
        np.testing.assert_allclose(
            np.asarray(mj.standard_errors(mdp, d, theta[m], horizon=T, checkpoint_every=None)), se[m], rtol=1e-10
        )
    covered = np.abs(theta - THETA_COV) <= 1.96 * se
    rate = covered.mean(axis=0)
    assert np.all((rate >= 0.91) & (rate <= 0.985)), rate
    # and the s.e. are the spread of the estimates (within the 7% sampling error of a s.d.)
    np.testing.assert_allclose(theta.std(axis=0), se.mean(axis=0), rtol=0.15)


# ---------------------------------------------------------------------- singular information
def _with_columns(extra):
    rng = np.random.default_rng(7)
    arrays = random_dense(rng, 5, 3, num_features=3)
    arrays["features"] = np.concatenate([arrays["features"], extra(arrays["features"])], axis=1)
    mdp = mj.TabularMDP(**arrays)
    return mdp, _sampled(mdp, jnp.array([0.8, -0.5, 0.3, 0.0]), 50, 8)


@pytest.mark.parametrize(
    "extra,names,cols",
    [
        (lambda f: f[:, 1:2], r"params\[1\], params\[3\]", "feature columns 1, 3 "),
        (lambda f: np.ones((f.shape[0], 1)), r"params\[3\] ", "feature column 3 "),
    ],
    ids=["identical columns", "constant column"],
)
def test_singular_information_names_the_columns(extra, names, cols, x64):
    mdp, demos = _with_columns(extra)
    theta = jnp.array([0.8, -0.5, 0.3, 0.0])
    with pytest.raises(ValueError, match=f"singular.*do not determine {names}.*{cols}of mdp.features"):
        mj.standard_errors(mdp, demos, theta, horizon=T, checkpoint_every=None)
    # the penalty's N·l2·I makes it invertible: the Laplace standard errors are finite
    se = np.asarray(mj.standard_errors(mdp, demos, theta, horizon=T, l2=0.1, checkpoint_every=None))
    assert np.all(np.isfinite(se)) and np.all(se > 0)


def test_singular_bias_is_named(x64):
    """Without terminal states a constant shift of the reward changes no policy: the bias."""
    mdp, demos, theta, _ = _dense_case()
    with pytest.raises(ValueError, match=r"do not determine params\[1\] \(the bias\)"):
        mj.standard_errors(
            mdp,
            demos,
            (theta, jnp.array(0.0)),
            horizon=T,
            reward_model=mj.linear_reward(bias=True),
            checkpoint_every=None,
        )


def test_not_a_maximum_is_an_error(x64):
    """reward = f · (c ⊙ p²) at p = 0: the information is -2 c ⊙ ∂LL/∂θ; with c = sign(∂LL/∂θ)
    every direction curves upward."""
    mdp, demos, _, _ = _dense_case()
    g = jax.grad(lambda t: mj.log_likelihood(mdp, mdp.features @ t, demos, horizon=T))(jnp.zeros(3))
    c = jnp.sign(g)
    with pytest.raises(ValueError, match="not positive definite.*not a maximum"):
        mj.standard_errors(
            mdp, demos, jnp.zeros(3), horizon=T, reward_model=lambda p, f: f @ (c * p**2), checkpoint_every=None
        )


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "change,match",
    [
        (dict(demos=np.ones(5)), "demos must be a maxent_jax.Demonstrations"),
        (dict(params=None), "params is required"),
        (dict(params=jnp.zeros(2)), r"params of linear_reward\(\) must have shape \[K\] = \(3,\)"),
        (dict(params=jnp.array([0.0, np.nan, 0.0])), "params has a non-finite value"),
        (dict(l2=-1.0), "l2 must be a finite number >= 0"),
        (dict(l2=np.inf), "l2 must be a finite number >= 0"),
        (dict(l2=[0.1, 0.2]), "l2 must be a finite number >= 0"),
        (dict(rcond=2.0), r"rcond must be None or a number in \(0, 1\)"),
        (dict(horizon=0), "horizon must be a positive int"),
        (dict(method="nope"), "method must be one of"),
        (dict(horizon=None), "needs discount < 1"),
    ],
)
def test_bad_input_raises_value_error(change, match, x64):
    mdp, demos, theta, _ = _dense_case()
    kwargs = dict(demos=demos, params=theta, horizon=T)
    kwargs.update(change)
    with pytest.raises(ValueError, match=match):
        mj.standard_errors(mdp, kwargs.pop("demos"), kwargs.pop("params"), **kwargs)


def test_traced_input_is_refused(x64):
    mdp, demos, theta, _ = _dense_case()
    with pytest.raises(ValueError, match="runs eagerly"):
        jax.jit(lambda t: mj.standard_errors(mdp, demos, t, horizon=T))(theta)
