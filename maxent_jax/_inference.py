"""Standard errors of reward parameters from the observed information of the likelihood.

The observed information is minus the Hessian of the *total* log-likelihood of the N
demonstrations, ``Σ_n log P(ζ_n | θ) = N · log_likelihood``, taken with ``jax.hessian`` with
respect to the reward model's parameters flattened by ``jax.flatten_util.ravel_pytree``; its
inverse is the asymptotic covariance of the maximum-likelihood estimate, and the standard
errors are the square roots of that inverse's diagonal.

With ``l2 > 0`` the information is that of the objective ``fit`` maximises, scaled to the total:
``-∇²(N · log_likelihood) + N · l2 · I``. ``fit(..., l2=l2)`` returns the maximum of
``log_likelihood - l2/2 |θ|²``, i.e. the posterior mode under a Gaussian prior θ ~ N(0, I/(N·l2));
the curvature of that objective at its maximum is the (Laplace) posterior precision of the
estimate ``fit`` returns, and it stays invertible where the likelihood alone is flat (identical
feature columns: the penalty splits their sum evenly, and the standard error of each part then
reflects the prior, not the data). Pass ``l2=0`` for the classical (unpenalised) standard errors.

Cost: one Hessian is P forward-over-reverse passes (P = number of parameters) and a [P, P]
matrix: meant for linear rewards and other models of a few hundred parameters at most.
"""

from __future__ import annotations

import functools
from typing import Callable, Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from maxent_jax import _validation as V
from maxent_jax._fit_setup import setup
from maxent_jax._linear import linear_apply, linear_bias_apply, linear_bias_inert_apply
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.likelihood import log_probs
from maxent_jax.planning import reward_to_sa, warn_unconverged
from maxent_jax.rewards import RewardModel

Array = jax.Array

_STATIC = ("apply_fn", "horizon", "method", "boundary", "tol", "max_iterations", "ll_opts")


def total_log_likelihood(
    params, mdp, demos, groups, l2, discount, *, apply_fn, horizon, method, boundary, tol, max_iterations, ll_opts=()
):
    """``(Σ_n log P(ζ_n) - N · l2/2 · |params|², converged)``: N times the objective of ``fit``
    (prepared demonstrations, ``groups`` from ``likelihood.goal_groups``). Traceable."""
    r_sa = reward_to_sa(mdp, apply_fn(params, mdp.features))
    lp, converged = log_probs(
        mdp,
        r_sa,
        discount,
        demos,
        groups,
        horizon=horizon,
        method=method,
        boundary=boundary,
        tol=tol,
        max_iterations=max_iterations,
        **dict(ll_opts),
    )
    penalty = 0.5 * l2 * sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(params))
    return jnp.sum(lp) - demos.num_trajectories * penalty, converged


@functools.partial(jax.jit, static_argnames=_STATIC)
def information(params, mdp, demos, groups, l2, discount, **static):
    """``([P, P] observed information, converged)``: minus ``jax.hessian`` of
    :func:`total_log_likelihood` in the flattened parameters (``ravel_pytree`` order).
    Traceable and vmappable (the coverage test vmaps it over data sets)."""
    flat, unravel = ravel_pytree(params)
    hess, converged = jax.hessian(
        lambda x: total_log_likelihood(unravel(x), mdp, demos, groups, l2, discount, **static), has_aux=True
    )(flat)
    return -hess, converged


@functools.partial(jax.jit, static_argnames=_STATIC)
def _information_and_gradient(params, mdp, demos, groups, l2, discount, **static):
    """:func:`information` and the gradient of :func:`total_log_likelihood` (flattened) from
    the same pass: ``(info [P, P], grad [P], converged)``."""
    flat, unravel = ravel_pytree(params)

    def grad(x):
        g, converged = jax.grad(
            lambda x: total_log_likelihood(unravel(x), mdp, demos, groups, l2, discount, **static), has_aux=True
        )(x)
        return g, (g, converged)

    hess, (g, converged) = jax.jacfwd(grad, has_aux=True)(flat)
    return -hess, g, converged


GRADIENT_SE = 0.1
"""``standard_errors`` warns when one Newton step from ``params`` (``I⁻¹ ∇``, the way to the
maximum of a quadratic objective) moves a parameter by more than this many of its standard
errors: ``params`` is then measurably not the maximum whose curvature the errors describe."""


def _warn_if_not_stationary(grad: np.ndarray, cov: np.ndarray, names) -> None:
    step = cov @ grad
    se = np.sqrt(np.diag(cov))
    z = np.abs(step) / np.where(se > 0, se, np.inf)
    if not z.size or not np.max(z) > GRADIENT_SE:
        return
    import warnings

    i = int(np.argmax(z))
    gain = 0.5 * float(grad @ step)
    warnings.warn(
        f"standard_errors: params is not a maximum of the objective: its gradient has norm "
        f"{float(np.linalg.norm(grad)):.3g} (total log-likelihood per unit of the parameters), "
        f"and a Newton step would move {names[i]} by {float(z[i]):.3g} standard errors (more than "
        f"GRADIENT_SE = {GRADIENT_SE}) and raise the total log-likelihood by {gain:.3g}. The "
        "standard errors describe the curvature at the maximum: fit to convergence first (more "
        "steps, or optimizer=optax.lbfgs())",
        UserWarning,
        stacklevel=3,
    )


def parameter_names(params) -> list:
    """The name of each flattened parameter, in ``ravel_pytree`` order: ``params[3]`` for a
    ``[K]`` vector, ``params[0][3]`` / ``params[1]`` for ``(w, b)``, and so on."""
    names = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        base = "params" + jax.tree_util.keystr(path)
        shape = np.shape(leaf)
        if shape == ():
            names.append(base)
        else:
            names.extend(f"{base}[{', '.join(map(str, i))}]" for i in np.ndindex(*shape))
    return names


def _feature_columns(apply_fn, indices, num_params) -> Optional[str]:
    """For the linear reward models, the feature columns the flat ``indices`` weight."""
    if apply_fn is linear_apply:
        cols = list(indices)
    elif apply_fn in (linear_bias_apply, linear_bias_inert_apply):  # setup may swap in the inert one
        cols = [i for i in indices if i < num_params - 1]
        if len(cols) < len(indices):
            return f"feature columns {', '.join(map(str, cols))} and the bias" if cols else "the bias"
    else:
        return None
    return f"feature column{'s' if len(cols) > 1 else ''} {', '.join(map(str, cols))} of mdp.features"


def _direction(vec, names) -> str:
    parts = [(c, n) for c, n in zip(vec, names) if abs(c) > 1e-3]
    parts.sort(key=lambda t: -abs(t[0]))
    sign = -1.0 if parts and parts[0][0] < 0 else 1.0  # the largest component positive
    return " ".join(f"{'+' if sign * c > 0 else '-'} {abs(c):.3g}·{n}" for c, n in parts).lstrip("+ ")


def _check_information(info: np.ndarray, names, apply_fn, rcond: float):
    """Eigen-decomposition of the symmetric information; ValueError when it is not positive
    definite, naming the parameters (and feature columns) of its flat or rising directions."""
    if not np.all(np.isfinite(info)):
        i, j = V.first_bad(~np.isfinite(info))
        raise ValueError(
            f"standard_errors: the observed information is not finite (entry "
            f"{names[i]}, {names[j]}: {info[i, j]}); the likelihood overflows at "
            "these params: rescale the features or check the params"
        )
    info = 0.5 * (info + info.T)
    w, v = np.linalg.eigh(info)
    scale = float(np.max(np.abs(w))) if w.size else 0.0
    cut = rcond * scale
    flat = np.abs(w) <= cut if scale > 0 else np.ones(w.shape, bool)
    if flat.any():
        null = v[:, flat]
        involved = [int(i) for i in np.flatnonzero(np.sum(null**2, axis=1) > 1e-6)]
        cols = _feature_columns(apply_fn, involved, len(names))
        dirs = "; ".join(_direction(null[:, k], names) for k in range(min(null.shape[1], 3)))
        raise ValueError(
            f"standard_errors: the observed information is singular ({int(flat.sum())} "
            f"eigenvalue{'s' if flat.sum() > 1 else ''} within rcond={rcond:.3g} of 0, largest "
            f"{scale:.4g}): the demonstrations do not determine "
            f"{', '.join(names[i] for i in involved)}"
            + (f" ({cols})" if cols else "")
            + f"; the log-likelihood is flat along {dirs}. Identical or linearly dependent "
            "feature columns, or a feature that no choice of action changes, do this: drop or "
            "merge those columns, or pass l2 > 0 (the information then includes N·l2·I)"
        )
    if w[0] < -cut:
        raise ValueError(
            f"standard_errors: the observed information is not positive definite (eigenvalue "
            f"{w[0]:.4g}, largest {w[-1]:.4g}): the log-likelihood curves upward along "
            f"{_direction(v[:, 0], names)}, so params is not a maximum: fit to convergence first "
            "(ziebart2008 with stochastic dynamics and non-linear reward models are not concave)"
        )
    return w, v


def _checked_inputs(demos, params, l2, rcond):
    if not isinstance(demos, Demonstrations):
        raise ValueError(
            "standard_errors: demos must be a maxent_jax.Demonstrations (the "
            f"likelihood needs trajectories), got {type(demos).__name__}"
        )
    if params is None:
        raise ValueError("standard_errors: params is required (the fitted parameters, e.g. fit(...).params)")
    if not V.is_concrete(params, l2, demos):
        raise ValueError(
            "standard_errors runs eagerly (it checks the information matrix on the "
            "host): call it outside jit / vmap / grad; inside them use "
            "maxent_jax._inference.information"
        )
    l2_arr = np.asarray(l2)
    if l2_arr.shape != () or not np.issubdtype(l2_arr.dtype, np.number) or not np.isfinite(l2_arr) or l2_arr < 0:
        raise ValueError(f"standard_errors: l2 must be a finite number >= 0, got {l2!r}")
    if rcond is not None and (isinstance(rcond, bool) or not isinstance(rcond, (int, float)) or not 0 < rcond < 1):
        raise ValueError(f"standard_errors: rcond must be None or a number in (0, 1), got {rcond!r}")


def covariance(
    mdp,
    demos,
    params,
    *,
    horizon,
    method="causal",
    boundary="fixed",
    discount=1.0,
    reward_model=None,
    l2=0.0,
    tol=1e-6,
    max_iterations=10_000,
    receding=False,
    goal_batch_size="auto",
    checkpoint_every="auto",
    mesh=None,
    rcond=None,
):
    """``(cov [P, P] float64 NumPy, unravel, names)``: the inverse observed information in the
    flattened parameters, ``unravel`` (flat ``[P]`` -> pytree like ``params``) and the ``[P]``
    parameter names. Arguments and errors as in :func:`standard_errors` (for the standard error
    of a function of the parameters by the delta method, e.g. a ratio of weights)."""
    cov, unravel, names, _ = _covariance(
        mdp,
        demos,
        params,
        horizon=horizon,
        method=method,
        boundary=boundary,
        discount=discount,
        reward_model=reward_model,
        l2=l2,
        tol=tol,
        max_iterations=max_iterations,
        receding=receding,
        goal_batch_size=goal_batch_size,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
        rcond=rcond,
    )
    return cov, unravel, names


def _covariance(
    mdp,
    demos,
    params,
    *,
    horizon,
    method,
    boundary,
    discount,
    reward_model,
    l2,
    tol,
    max_iterations,
    receding,
    goal_batch_size,
    checkpoint_every,
    mesh,
    rcond,
):
    """:func:`covariance` and the flat gradient of the total objective at ``params``."""
    _checked_inputs(demos, params, l2, rcond)
    mdp, demos, _, reward_model, params, groups, ll_opts = setup(
        mdp,
        demos,
        horizon=horizon,
        method=method,
        boundary=boundary,
        discount=discount,
        reward_model=reward_model,
        params=params,
        gradient="likelihood",
        key=None,
        receding=receding,
        goal_batch_size=goal_batch_size,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
    )
    dtype = V.float_dtype()
    flat, unravel = ravel_pytree(params)
    info, grad, converged = _information_and_gradient(
        params,
        mdp,
        demos,
        groups,
        jnp.asarray(l2, dtype),
        jnp.asarray(discount, dtype),
        apply_fn=reward_model.apply,
        horizon=horizon,
        method=method,
        boundary=boundary,
        tol=float(tol),
        max_iterations=int(max_iterations),
        ll_opts=ll_opts,
    )
    if horizon is None:
        warn_unconverged(converged, "standard_errors", max_iterations, discount)
    info = np.asarray(info, np.float64)
    if rcond is None:
        # numpy.linalg.matrix_rank's cut (P·eps of the largest eigenvalue) times 100: the
        # Hessian is a sum over trajectories and steps, whose rounding reaches ~10-100 eps
        # (identical columns gave |λ| ~ 1e-16 of the largest in float64, 1e-14 in float32).
        rcond = 100 * max(flat.size, 1) * float(jnp.finfo(flat.dtype).eps)
    names = parameter_names(params)
    w, v = _check_information(info, names, reward_model.apply, rcond)
    cov = (v / w) @ v.T
    return cov, unravel, names, np.asarray(grad, np.float64)


def standard_errors(
    mdp,
    demos: Demonstrations,
    params,
    *,
    horizon: Optional[int],
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    discount=1.0,
    reward_model: RewardModel | Callable | None = None,
    l2=0.0,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    receding: bool = False,
    goal_batch_size: int | Literal["auto"] | None = "auto",
    checkpoint_every: int | Literal["auto"] | None = "auto",
    mesh=None,
    rcond: Optional[float] = None,
):
    """Standard errors of reward parameters: a pytree shaped like ``params``.

    The square roots of the diagonal of the inverse observed information
    ``I = -∇²_θ Σ_n log P(ζ_n | θ) + N · l2 · I_P`` at ``params`` (N trajectories; ``jax.hessian``
    of N times :func:`log_likelihood` in the flattened parameters). At the maximum-likelihood
    estimate (``fit(..., l2=0)`` run to convergence) ``estimate ± 1.96 · s.e.`` is an asymptotic
    95% confidence interval. With ``l2 > 0`` the information is the curvature of the penalised
    objective ``fit`` maximises (times N): the Laplace posterior standard deviations under the
    prior θ ~ N(0, I/(N·l2)) that the penalty is, finite even where the data leave a direction
    undetermined (see ``maxent_jax/_inference.py``).

    Args:
      mdp, demos, params: the MDP, the :class:`Demonstrations` the parameters were fitted to
        (with ``goals``: each trajectory conditioned on its own destination), and the
        parameters (e.g. ``fit(...).params``).
      horizon, method, boundary, discount, reward_model, l2: as in :func:`loss_and_grad` and
        :func:`fit`; so are ``tol``, ``max_iterations``, ``receding``, ``goal_batch_size``,
        ``checkpoint_every`` and ``mesh``.
      rcond: eigenvalues of the information within ``rcond`` times the largest of 0 count as
        singular (default ``100 · P · eps`` of the parameters' dtype).

    Returns:
      A pytree like ``params`` (float, ≥ 0).

    Warns:
      UserWarning: ``params`` is not a maximum of the objective: one Newton step from it
        (``I⁻¹ ∇``) would move some parameter by more than :data:`GRADIENT_SE` (0.1) of its
        standard errors. The message names the gradient's norm, that parameter and the
        log-likelihood the step would gain; fit to convergence first.

    Raises:
      ValueError: what :func:`fit` rejects; demonstrations that are not ``Demonstrations``; no
        ``params``; ``l2`` not a finite number ≥ 0; traced inputs (it runs eagerly); a singular
        information (naming the parameters, and for linear rewards the feature columns, that
        the demonstrations do not determine, e.g. two identical feature columns); an information
        that is not positive definite (``params`` is not a maximum).
    """
    cov, unravel, names, grad = _covariance(
        mdp,
        demos,
        params,
        horizon=horizon,
        method=method,
        boundary=boundary,
        discount=discount,
        reward_model=reward_model,
        l2=l2,
        tol=tol,
        max_iterations=max_iterations,
        receding=receding,
        goal_batch_size=goal_batch_size,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
        rcond=rcond,
    )
    _warn_if_not_stationary(grad, cov, names)
    return unravel(jnp.asarray(np.sqrt(np.diag(cov))))  # unravel casts to the params' dtypes
