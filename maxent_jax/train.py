"""Learning reward parameters from demonstrations: ``fit``.

The objective (default ``gradient="likelihood"``) is the mean log-likelihood of the demonstrated
actions minus ``l2 / 2 · |params|²``, maximised with any optax optimizer; its gradient is
``jax.grad``. ``gradient="feature_matching"`` follows instead the classic gradient of Ziebart 2008
and imitation's ``mce_irl``: (empirical - expected) discounted state-action counts
Σ_t γ^t D_t(s, a) over the T decisions, pulled back through the reward model (for a linear reward:
empirical minus expected feature counts), with expected counts from the demonstrations' own start
distribution. That is the gradient of the discounted MCE objective (the dual
E_{s0}[V_0(s0)] - Σ_t γ^t E_D[r(s_t, a_t)], whose planner is soft value iteration with the same γ).
The two gradients coincide for deterministic dynamics, γ = 1 and full-length demonstrations; with
stochastic dynamics the likelihood gradient has an extra zero-mean term from the dynamics' noise.
Either way ``History.loss`` is the objective whose gradient is followed (the negative mean
log-likelihood, or that dual), so a line search (``optax.lbfgs()``) and a logged curve see one
function.

Instead of ``Demonstrations``, ``gradient="feature_matching"`` also takes the demonstrations'
occupancy measure (imitation's ``MCEIRL(demonstrations=<array>)``): see :func:`fit`.

The whole optimisation runs as ``lax.scan`` over steps inside one jitted function (compiled
once per configuration and shape; with ``progress=True`` the steps run in equal chunks of one
compiled scan each, and a tqdm bar moves between chunks).
"""

from __future__ import annotations

import collections
import functools
from typing import Any, Callable, Literal, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from maxent_jax import _batched_fit, _fit_loop
from maxent_jax import _validation as V
from maxent_jax._fit_loop import KEYS_KEPT, OptimizerKey, chunk_done, chunking, optimizer_key, progress_bar
from maxent_jax._fit_loop import structure, unwrap
from maxent_jax._fit_setup import GRADIENTS as GRADIENTS  # re-exported: importable from here
from maxent_jax._fit_setup import empirical_s, empirical_sa, setup
from maxent_jax._likelihood_core import prepare
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.likelihood import log_probs
from maxent_jax.planning import (
    check_options,
    goal_boundary,
    reward_to_sa,
    soft_backup,
    soft_value_iteration,
)
from maxent_jax.rewards import RewardModel
from maxent_jax.visitation import (
    discounted_occupancy,
    discounted_state_action_occupancy,
    state_action_visitation,
    state_visitation,
)

__all__ = [
    "FitResult",
    "History",
    "Restarts",
    "RestartsWarning",
    "demonstration_occupancy",
    "fit",
    "loss_and_grad",
]

Array = jax.Array


OPTIMIZERS = ("adam", "lbfgs")
"""The optimizers ``fit`` and ``sweep`` take by name (as ``routing.fit_maxent`` does): ``"adam"``
is the default, Adam at ``learning_rate``; ``"lbfgs"`` is ``optax.lbfgs()`` (no learning rate)."""


def resolve_optimizer(optimizer, where: str = "fit") -> Optional[optax.GradientTransformation]:
    """``optimizer`` as ``fit`` runs it: None for Adam at ``learning_rate`` (None or ``"adam"``),
    ``optax.lbfgs()`` for ``"lbfgs"``, an optax ``GradientTransformation`` as it is; ValueError
    for anything else."""
    if optimizer is None:
        return None
    if isinstance(optimizer, str):
        if optimizer == "adam":
            return None
        if optimizer == "lbfgs":
            return optax.lbfgs()
        raise ValueError(
            f"{where}: optimizer must be an optax GradientTransformation or one of {OPTIMIZERS}, got {optimizer!r}"
        )
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(
            f"{where}: optimizer must be an optax GradientTransformation (e.g. "
            f"optax.adam(0.05), optax.lbfgs()) or one of {OPTIMIZERS}, got "
            f"{type(optimizer).__name__}"
        )
    return optimizer


class History(NamedTuple):
    """Per-step training curves, each ``[steps]``: the loss (negative mean log-likelihood plus the
    L2 term; with ``gradient="feature_matching"``, the MCE dual plus the L2 term: the objective
    whose gradient the step follows, see :func:`loss_and_grad`),
    the gradient's global norm, |E_demo f - E_model f|₂ (or the L1 distance of the occupancies
    when the MDP has no features), and ``finite`` (bool: the loss, the gradient and the updated
    parameters of that step are all finite). The loss of parameters whose reward is not finite is
    NaN. An eager ``fit`` raises at the first non-finite step; under ``jit``/``vmap`` (sweeps)
    ``finite`` is the only report."""

    loss: Array
    grad_norm: Array
    feature_gap: Array
    finite: Array


class Restarts(NamedTuple):
    """Every start of ``fit(..., restarts=K)``, each leaf with a leading ``[K]`` axis.

    ``starts`` and ``params`` (first and final parameters), ``history`` (:class:`History`,
    ``[K, steps]`` leaves), ``loss`` ``[K]`` (the objective at the final parameters, as
    ``History.loss`` defines it: negative mean log-likelihood plus the L2 term, or the MCE dual
    plus the L2 term with ``gradient="feature_matching"``), ``log_likelihood`` ``[K]`` (mean, at the final
    parameters; None with an occupancy measure), ``best`` (the index returned in
    ``FitResult.params``: the smallest finite ``loss``) and ``spread`` (max - min of the finite
    ``loss``: 0 when every start ended at one objective; more than
    ``RESTARTS_RTOL · max(1, |loss[best]|)`` warns :class:`RestartsWarning`).

    Starts that all agree do not prove the optimum global (they may share one basin); starts that
    disagree show the objective has several, and more restarts may find a better one.
    """

    starts: Any
    params: Any
    history: History
    loss: Array
    log_likelihood: Array
    best: Array
    spread: Optional[Array] = None


RESTARTS_RTOL = 1e-3


class RestartsWarning(UserWarning):
    """``fit(..., restarts=K)``: the starts ended at final objectives further apart than
    ``RESTARTS_RTOL · max(1, |best|)`` (``Restarts.spread``): the objective has several local
    optima (or the starts have not converged), and more restarts may find a better one."""


def _warn_if_restarts_disagree(loss) -> Optional[Array]:
    """``max - min`` of the finite final losses (NaN if none is finite); warns eagerly when they
    disagree."""
    finite = jnp.isfinite(loss)
    spread = jnp.where(
        finite.any(), jnp.max(jnp.where(finite, loss, -jnp.inf)) - jnp.min(jnp.where(finite, loss, jnp.inf)), jnp.nan
    )
    if V.is_concrete(loss):
        lo = float(jnp.min(jnp.where(finite, loss, jnp.inf)))
        if np.isfinite(float(spread)) and float(spread) > RESTARTS_RTOL * max(1.0, abs(lo)):
            import warnings

            vals = ", ".join(f"{float(x):.6g}" for x in np.asarray(loss))
            warnings.warn(
                f"fit: the {len(vals.split(', '))} restarts ended at different objectives "
                f"({vals}; spread {float(spread):.3g}): the objective has several local "
                "optima or the starts have not converged; the best is returned, and more "
                "restarts (or a larger restart_scale) may find a better one",
                RestartsWarning,
                stacklevel=4,
            )  # fit -> _optimise -> here
    return spread


class FitResult(NamedTuple):
    """``params`` (the reward model's), ``reward`` (the learned reward array on the MDP),
    ``history`` (:class:`History`, ``[steps]`` leaves), ``opt_state`` (to resume), and
    ``restarts`` (:class:`Restarts` with ``fit(..., restarts=K)``, else None); with restarts the
    first four are those of the best start."""

    params: Any
    reward: Array
    history: History
    opt_state: Any
    restarts: Optional[Restarts] = None


KINDS = ("state", "state_action")


def demonstration_occupancy(
    mdp,
    demos: Demonstrations,
    *,
    horizon: Optional[int],
    discount=1.0,
    kind: Literal["state", "state_action"] = "state",
) -> Array:
    """The demonstrations' (discounted) occupancy measure, per trajectory.

    ``kind="state"``: ``[S]``, Σ_t γ^t [s_t = s] over t = 0..T (T + 1 rows, the state reached after
    the last decision included): imitation's ``MCEIRL`` occupancy of trajectories
    (``demo_state_om``), to compare with imitation's ``Dcum`` (see docs/imitation.md). A trajectory
    that ends in a terminal state before T keeps counting it (terminal states absorb).
    ``kind="state_action"``: ``[S, A]``, Σ_{t < length} γ^t [s_t = s, a_t = a] over the
    decisions: the counts whose difference from the model's is the discounted MCE gradient.

    ``fit(mdp, occupancy, gradient="feature_matching", ...)`` accepts either.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    check_options("causal", "fixed", horizon, discount)
    demos = prepare(mdp, demos, horizon)
    fn = empirical_s if kind == "state" else empirical_sa
    return fn(mdp, demos, horizon, jnp.asarray(discount, V.float_dtype()))


def _expected(mdp, r_sa, d0, *, kind, horizon, discount, method, boundary, tol, max_iterations):
    """The model's discounted occupancy (``[S]`` over T + 1 rows for ``kind="state"``, ``[S, A]``
    over the T decisions otherwise) and the soft values it came from."""
    sv = soft_value_iteration(
        mdp,
        r_sa,
        horizon=horizon,
        discount=discount,
        method=method,
        boundary=boundary,
        tol=tol,
        max_iterations=max_iterations,
    )
    if horizon is None:
        occ = discounted_occupancy if kind == "state" else discounted_state_action_occupancy
        return occ(mdp, sv.policy, discount=discount, initial=d0), sv
    w = discount ** jnp.arange(horizon + 1)
    if kind == "state":
        return w @ state_visitation(mdp, sv.policy, initial=d0), sv
    return jnp.einsum("t,tsa->sa", w[:horizon], state_action_visitation(mdp, sv.policy, initial=d0)), sv


def _state_form(mdp, r_s, d0, *, horizon, discount, method, boundary, tol, max_iterations):
    """The MCE dual for a state occupancy ``[S]`` in imitation's convention: ``(expected [S],
    W_0 [S])``.

    The occupancy counts T + 1 state rows (the state after the last decision included, and an
    absorbed terminal state at every row it sits), while E_{s0}[V_0] of soft value iteration
    covers the T decisions only; imitation's update (T + 1 expected rows under the T-decision
    policy) is the gradient of no function (its Jacobian is not symmetric, tests/test_train.py).
    The objective here is the log-partition function of the model whose path reward counts the
    same rows, R(ζ) = Σ_{t=0}^{T} γ^t r(s_t): W_T = V_T + r, W_t = r + log Σ_a exp(γ E W_{t+1})
    (``method="causal"``), and an absorbed terminal state collects r at every row it sits
    (W_t = r + γ W_{t+1} there; infinite horizon: r / (1 - γ), folded into the reward of the moves
    into it). Its gradient in r is Σ_t γ^t D_t(s) over the T + 1 rows under W's own policy, which
    is what is returned (with ``method="ziebart2008"`` and stochastic dynamics the forward pass is,
    as everywhere, the seed's approximation)."""
    term = mdp.terminal_mask
    if horizon is None:
        into_terminal = mdp.expected_next(jnp.where(term, r_s, 0.0))
        shaped = r_s[:, None] + discount / (1 - discount) * into_terminal
        sv = soft_value_iteration(
            mdp, shaped, horizon=None, discount=discount, method=method, tol=tol, max_iterations=max_iterations
        )
        w0 = jnp.where(term, r_s / (1 - discount), sv.v)
        return discounted_occupancy(mdp, sv.policy, discount=discount, initial=d0), w0
    r_sa = reward_to_sa(mdp, r_s)
    _, v_T = goal_boundary(mdp, r_sa, discount, boundary, None, max_iterations=max_iterations)
    ops = mdp.planes()
    r_as = r_sa.T

    def step(w_next, _):
        b = soft_backup(ops, r_as, w_next, discount, method, v_terminal=r_s + discount * w_next)
        return b.v, b.policy

    w0, policy = jax.lax.scan(step, v_T + r_s, None, length=horizon, reverse=True)
    d = state_visitation(mdp, jnp.swapaxes(policy, -1, -2), initial=d0)
    return (discount ** jnp.arange(horizon + 1)) @ d, w0


def _objective(
    mdp,
    demos,
    discount,
    l2,
    groups=None,
    *,
    apply_fn,
    horizon,
    method,
    boundary,
    gradient,
    kind,
    tol,
    max_iterations,
    ll_opts=(),
):
    """``params -> (loss, grads, feature_gap)``: the one definition of what ``fit`` optimises.

    ``kind`` is ``"demos"`` (``demos`` is :class:`Demonstrations`) or a :data:`KINDS` entry
    (``demos`` is the target occupancy measure, ``[S]`` or ``[S, A]``). ``groups``: the
    demonstrations' goal groups (None without goals); ``ll_opts``: the likelihood's options
    (receding, goal_batch_size, checkpoint_every, mesh) as a tuple of pairs.
    """
    features = mdp.features
    opts = dict(
        horizon=horizon, discount=discount, method=method, boundary=boundary, tol=tol, max_iterations=max_iterations
    )
    if kind == "demos":
        d0 = demos.initial_distribution(mdp.num_states)
        emp = empirical_sa(mdp, demos, horizon, discount)
    else:
        d0 = mdp.initial
        emp = demos
    state = kind == "state"
    if features is None:
        f = None
    else:
        f = features if state else mdp.state_action_features

    def reward_of(p):
        r = apply_fn(p, features)
        return r if state else reward_to_sa(mdp, r)

    def penalty(p):
        return 0.5 * l2 * sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(p))

    ll_opts = dict(ll_opts)

    def neg_ll_r(r_sa):
        return -jnp.mean(
            log_probs(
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
                **ll_opts,
            )[0]
        )

    def neg_ll(p):
        return neg_ll_r(reward_of(p))

    def fn(p):
        if groups is not None or ll_opts.get("receding"):
            # Per-trajectory goals or RHIP: no single policy's visitation gives the expected
            # counts; ∂(mean log-likelihood)/∂r is (empirical - expected) state-action counts
            # (exactly so for deterministic dynamics), so one reverse pass gives both.
            r, pullback = jax.vjp(reward_of, p)
            loss_data, g_r = jax.value_and_grad(neg_ll_r)(r)
            (grads,) = pullback(g_r)
            exp = emp + g_r
        elif gradient == "likelihood":
            loss_data, grads = jax.value_and_grad(neg_ll)(p)
            exp, _ = _expected(mdp, reward_of(p), d0, kind="state_action", **opts)
        else:
            # The MCE dual E_{s0}[V_0(s0)] - <demonstrated occupancy, r>, with the forward pass's
            # expected counts as its gradient (exact for method="causal": ∂V_0/∂r is the
            # policy's discounted occupancy). With Demonstrations, s0 ~ their own first states.
            r, pullback = jax.vjp(reward_of, p)
            if state:
                exp, v0 = _state_form(mdp, r, d0, **opts)
            else:
                exp, sv = _expected(mdp, r, d0, kind="state_action", **opts)
                v0 = sv.v if horizon is None else sv.v[0]
            (grads,) = pullback((exp - emp).astype(r.dtype))
            loss_data = d0 @ v0 - jnp.sum(emp * r)
        grads = jax.tree_util.tree_map(lambda g, x: g + l2 * x, grads, p)
        diff = emp - exp
        if f is not None:
            gap = jnp.linalg.norm(jnp.tensordot(diff, f, axes=diff.ndim))
        else:
            gap = jnp.sum(jnp.abs(diff))
        return loss_data + penalty(p), grads, gap

    return fn


@functools.partial(
    jax.jit,
    static_argnames=(
        "apply_fn",
        "optimizer",
        "horizon",
        "method",
        "boundary",
        "gradient",
        "kind",
        "num_steps",
        "tol",
        "max_iterations",
        "ll_opts",
    ),
)
def _run(
    params,
    opt_state,
    mdp,
    demos,
    learning_rate,
    l2,
    discount,
    groups=None,
    *,
    apply_fn,
    optimizer,
    horizon,
    method,
    boundary,
    gradient,
    kind,
    num_steps,
    tol,
    max_iterations,
    ll_opts=(),
):
    opt = unwrap(optimizer) if optimizer is not None else optax.adam(learning_rate)
    objective = _objective(
        mdp,
        demos,
        discount,
        l2,
        groups,
        apply_fn=apply_fn,
        horizon=horizon,
        method=method,
        boundary=boundary,
        gradient=gradient,
        kind=kind,
        tol=tol,
        max_iterations=max_iterations,
        ll_opts=ll_opts,
    )

    def value_fn(p):
        return objective(p)[0]

    def step(carry, _):
        p, s = carry
        loss, grads, gap = objective(p)
        # A non-finite reward has no likelihood: its loss is NaN, whatever the engine returns.
        inputs_ok = _all_finite(p) & _all_finite(apply_fn(p, mdp.features))
        loss = jnp.where(inputs_ok, loss, jnp.nan)
        updates, s = _update(opt, grads, s, p, loss, value_fn)
        p_new = optax.apply_updates(p, updates)
        finite = jnp.isfinite(loss) & _all_finite(grads) & _all_finite(p_new)
        return (p_new, s), (loss, optax.tree.norm(grads), gap, finite)

    (params, opt_state), hist = jax.lax.scan(step, (params, opt_state), None, length=num_steps)
    return params, opt_state, History(*hist)


def _update(opt, grads, state, params, loss, value_fn):
    """``opt.update`` for any optax transformation: one with extra arguments
    (``GradientTransformationExtraArgs``, e.g. ``optax.lbfgs()``, whose line search evaluates the
    objective at trial points) gets ``value``, ``grad`` and ``value_fn`` (the loss, as
    ``History.loss`` defines it, of the parameters alone); a plain one ignores them."""
    if isinstance(opt, optax.GradientTransformationExtraArgs):
        return opt.update(grads, state, params, value=loss, grad=grads, value_fn=value_fn)
    return opt.update(grads, state, params)


def _all_finite(tree) -> Array:
    return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


_STATIC = ("apply_fn", "horizon", "method", "boundary", "gradient", "kind", "tol", "max_iterations", "ll_opts")


def _batched_options(static, mdp):
    """The keyword arguments of the explicit-batch loop (``_batched_fit``) for ``static`` on
    ``mdp``, or None where it does not cover the configuration."""
    if not _batched_fit.covers(
        kind=static["kind"],
        groups=None,
        horizon=static["horizon"],
        gradient=static["gradient"],
        optimizer=unwrap(static.get("optimizer")),
        ll_opts=static["ll_opts"],
    ):
        return None
    return dict(
        apply_fn=static["apply_fn"],
        horizon=static["horizon"],
        method=static["method"],
        boundary=static["boundary"],
        max_iterations=static["max_iterations"],
        every=_batched_fit.every_of(static["horizon"], static["ll_opts"], mdp),
    )


@functools.partial(jax.jit, static_argnames=("optimizer", "num_steps") + _STATIC)
def _run_restarts(params, opt_state, mdp, demos, learning_rate, l2, discount, groups=None, **static):
    """:func:`_run` for a leading ``[K]`` axis of ``params`` and ``opt_state``: the explicit-batch
    loop where it covers the configuration (one shared MDP and demonstrations), else a vmap."""
    opts = _batched_options(static, mdp) if groups is None else None
    if opts is not None:
        params, opt_state, hist = _batched_fit.run(
            params,
            opt_state,
            mdp,
            demos,
            empirical_sa(mdp, demos, static["horizon"], discount),
            learning_rate,
            l2,
            discount,
            1.0,
            optimizer=static["optimizer"],
            num_steps=static["num_steps"],
            **opts,
        )
        return params, opt_state, History(*hist)
    return jax.vmap(lambda p, s: _run(p, s, mdp, demos, learning_rate, l2, discount, groups, **static))(
        params, opt_state
    )


def _clear_compiled_loops() -> None:
    """Drop the programs of the loops that take an optimizer key (called when too many distinct
    optimizers have been seen: ``_fit_loop.optimizer_key``)."""
    for fn in (_run, _run_restarts, _batched_fit.run):
        fn.clear_cache()


_fit_loop.on_eviction(_clear_compiled_loops)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _final_losses(params, mdp, demos, l2, discount, groups=None, **static):
    """The objective (``History.loss``'s definition) at each of the ``[K]`` parameter sets: ``[K]``."""
    opts = _batched_options(static, mdp) if groups is None else None
    if opts is not None:
        emp = empirical_sa(mdp, demos, static["horizon"], discount)
        return _batched_fit.objective(mdp, demos, emp, discount, l2, 1.0, **opts)(params)[0]
    return jax.vmap(lambda p: _objective(mdp, demos, discount, l2, groups, **static)(p)[0])(params)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _loss_and_grad(params, mdp, demos, l2, discount, groups=None, **static):
    return _objective(mdp, demos, discount, l2, groups, **static)(params)[:2]


def loss_and_grad(
    mdp,
    demos,
    params,
    *,
    horizon: Optional[int],
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    discount=1.0,
    reward_model: RewardModel | Callable | None = None,
    l2=0.0,
    gradient: Literal["likelihood", "feature_matching"] = "likelihood",
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    receding: bool = False,
    goal_batch_size: int | Literal["auto"] | None = "auto",
    checkpoint_every: int | Literal["auto"] | None = "auto",
    mesh=None,
):
    """The objective and gradient one step of :func:`fit` uses, at ``params``: ``(loss, grads)``.

    ``loss`` is what ``fit`` records in ``History.loss``, plus ``l2 / 2 · |params|²``, and
    ``grads`` (the structure of ``params``) is its gradient:

    * ``gradient="likelihood"``: the negative mean log-likelihood of ``Demonstrations``, and
      ``jax.grad`` of it.
    * ``gradient="feature_matching"``: the MCE dual E_{s0}[V_0(s0)] - <demonstrated counts, r>
      (s0 from the demonstrations' first states, or ``mdp.initial`` with an occupancy), and as
      gradient expected minus demonstrated counts pulled back through the reward model. With
      ``Demonstrations``, ``[S, A]`` and ``[T, S, A]`` the counts are the T decisions' and V is
      soft value iteration's. With a state occupancy ``[S]`` / ``[T + 1, S]`` (imitation's T + 1
      rows) V is the log-partition function of the path reward Σ_{t=0}^{T} γ^t r(s_t) over the
      same rows (the state after the last decision, and an absorbed terminal state at every row,
      count): imitation's update on such an occupancy (T + 1 expected rows under the T-decision
      policy) is the gradient of no function, so this form plans with that final-state reward
      and differs from imitation's update by it.

    The gradient is exact for ``method="causal"`` (and for ``"ziebart2008"`` with deterministic
    dynamics); finite differences of ``loss`` check it (tests/test_fit_promises.py). With
    ``method="ziebart2008"`` and stochastic dynamics the feature-matching gradient is the seed's
    forward pass, not the dual's gradient. Arguments as in :func:`fit`. Jitted; call it inside
    your own loop (imitation's ``MCEIRL._train_step``).
    """
    mdp, demos, kind, reward_model, params, groups, ll_opts = setup(
        mdp,
        demos,
        horizon=horizon,
        method=method,
        boundary=boundary,
        discount=discount,
        reward_model=reward_model,
        params=params,
        gradient=gradient,
        key=None,
        receding=receding,
        goal_batch_size=goal_batch_size,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
    )
    dtype = V.float_dtype()
    return _loss_and_grad(
        params,
        mdp,
        demos,
        jnp.asarray(l2, dtype),
        jnp.asarray(discount, dtype),
        groups,
        apply_fn=reward_model.apply,
        horizon=horizon,
        method=method,
        boundary=boundary,
        gradient=gradient,
        kind=kind,
        tol=float(tol),
        max_iterations=int(max_iterations),
        ll_opts=ll_opts,
    )


def checked_steps(steps, where: str = "fit") -> int:
    """``steps`` as a Python int: a positive integer (NumPy integers included); ValueError else."""
    if isinstance(steps, (bool, np.bool_)) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"{where}: steps must be a positive int, got {steps!r}")
    return int(steps)


def check_learning_rate(learning_rate, where: str = "fit") -> None:
    """A concrete ``learning_rate`` (a number or an array of them) must be finite and > 0: a
    negative one would climb the loss instead of descending it."""
    if not V.is_concrete(learning_rate):
        return
    try:
        lr = np.asarray(learning_rate, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: learning_rate must be a number > 0, got {learning_rate!r}") from None
    if lr.size == 0 or not np.all(np.isfinite(lr)) or np.any(lr <= 0):
        raise ValueError(
            f"{where}: learning_rate must be finite and > 0, got {lr.tolist() if lr.ndim else float(lr)!r}"
        )


def _tracers_in(fn) -> bool:
    """Whether a callable (a reward model's ``apply``) closes over a tracer: fit is then being
    traced for a derivative or a ``jit`` of the caller even when its arrays are concrete."""
    found = []
    structure(fn, found)
    return bool(found)


_while_cache: "collections.OrderedDict[OptimizerKey, bool]" = collections.OrderedDict()


def _has_while(jaxpr) -> bool:
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "while":
            return True
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None and _has_while(getattr(inner, "jaxpr", inner)):
                    return True
    return False


def _runs_while_loop(opt, key) -> bool:
    """Whether ``opt.update`` runs a ``lax.while_loop`` (optax's line searches: ``lbfgs()``),
    which reverse mode cannot differentiate: traced once on a two-parameter quadratic."""
    if key is not None and key in _while_cache:
        return _while_cache[key]

    def update(p):
        return _update(opt, p, opt.init(p), p, jnp.sum(p**2), lambda q: jnp.sum(q**2))

    out = _has_while(jax.make_jaxpr(update)(jnp.zeros(2, V.float_dtype())).jaxpr)
    if key is not None and not key.tracers:
        _while_cache[key] = out
        while len(_while_cache) > KEYS_KEPT:
            _while_cache.popitem(last=False)
    return out


def _raise_if_not_finite(history: History, offset: int, restart: Optional[int] = None) -> None:
    """Eagerly: ValueError at the first step whose loss, gradient or update is not finite."""
    if not V.is_concrete(history.finite):
        return
    ok = np.asarray(history.finite)
    if ok.all():
        return
    idx = V.first_bad(~ok)
    where = f"restart {idx[0]}, step {offset + idx[-1]}" if ok.ndim == 2 else f"step {offset + idx[-1]}"
    loss = np.asarray(history.loss)[idx]
    raise ValueError(
        f"fit: the loss, the gradient or the parameters became non-finite at {where} "
        f"(loss {loss:.6g}); lower the learning rate, add l2, or rescale the features"
    )


def _restart_starts(base, key, restarts: int, scale: float):
    """``[K]`` starts: ``base`` itself first, then ``base + scale · N(0, 1)`` per leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(base)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    first = jnp.arange(restarts) == 0
    out = []
    for k, x in zip(keys, leaves):
        noise = jax.random.normal(k, (restarts,) + x.shape, x.dtype)
        keep = first.reshape((restarts,) + (1,) * x.ndim)
        out.append(x[None] + jnp.where(keep, 0.0, scale * noise).astype(x.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def fit(
    mdp,
    demos: Demonstrations,
    *,
    horizon: Optional[int],
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    discount=1.0,
    reward_model: RewardModel | Callable | None = None,
    params=None,
    optimizer: optax.GradientTransformation | Literal["adam", "lbfgs"] | None = None,
    learning_rate=0.05,
    steps: int = 200,
    l2=0.0,
    gradient: Literal["likelihood", "feature_matching"] = "likelihood",
    receding: bool = False,
    goal_batch_size: int | Literal["auto"] | None = "auto",
    checkpoint_every: int | Literal["auto"] | None = "auto",
    mesh=None,
    key=None,
    opt_state=None,
    progress: bool = False,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    restarts: Optional[int] = None,
    restart_scale: float = 1.0,
    implicit: Optional[bool] = None,
) -> FitResult:
    """Learn reward parameters by maximum (causal) entropy IRL.

    Args:
      mdp: ``TabularMDP`` or ``SparseMDP``; its ``features`` (``[S, K]`` or ``[S, A, K]``) feed the
        reward model (integer or boolean features are cast to the float dtype).
      demos: :class:`Demonstrations`, no trajectory longer than ``horizon``; or, with
        ``gradient="feature_matching"``, the demonstrations' occupancy measure per trajectory
        (imitation's ``MCEIRL(demonstrations=<array>)``, see :func:`demonstration_occupancy`):
        ``[S]`` (discounted state visits over t = 0..T, imitation's convention, for a state
        reward), ``[S, A]`` (discounted decisions t < T), or time-indexed ``[T + 1, S]`` /
        ``[T, S, A]`` (discounted and summed here). The model's counts then follow the same
        convention and start from ``mdp.initial``; ``History.loss`` is the MCE dual whose
        gradient ``fit`` follows (see :func:`loss_and_grad`).
      horizon, method, boundary, discount: as in ``soft_value_iteration``.
      reward_model: None (linear in ``mdp.features``), a :class:`RewardModel`
        (``linear_reward()``, ``mlp_reward(...)``), or any ``reward_fn(params, features)`` (then
        ``params`` is required).
      params: initial parameters (default ``reward_model.init(key, features)``); pass a previous
        result's ``params`` and ``opt_state`` to resume. Integer leaves are cast to the float
        dtype; non-finite values or a shape the reward model rejects raise ``ValueError``.
      optimizer: any optax ``GradientTransformation`` (default ``optax.adam(learning_rate)``),
        ``GradientTransformationExtraArgs`` included: those get ``value`` (the loss),
        ``grad`` and ``value_fn`` (the loss as a function of the parameters) in their update, so
        ``optax.lbfgs()`` and its zoom line search run inside the compiled loop. For a linear
        reward (``gradient="likelihood"`` with ``method="causal"``, or the MCE dual of
        ``"feature_matching"``: concave objectives) ``optax.lbfgs()`` is the one to reach for:
        it needs no learning rate and converges in tens of steps where Adam needs hundreds. Its
        line search differentiates ``value_fn`` with ``jax.grad``, which is the gradient
        ``fit`` uses wherever that is exact (see :func:`loss_and_grad`). Or a name from
        :data:`OPTIMIZERS`: ``"adam"`` (the default) or ``"lbfgs"`` (``optax.lbfgs()``).
        Compiled programs are reused for an equal optimizer, not only the same object: two
        ``optax.lbfgs()`` or ``optax.adam(1e-2)`` written inline compile once (equality looks
        into the optimizer's closures: code, and numbers, strings and small arrays by value).
        Closures holding anything else (an object of another class, an array of more than
        4096 entries, a traced value) are told apart by that object's identity, so a fresh one
        compiles again. Programs are kept for the last 32 distinct optimizers.
      learning_rate, l2: array leaves (vmap them for sweeps); ``learning_rate`` is used only by the
        default optimizer and must be finite and > 0 (checked when concrete).
      steps: number of optimisation steps (static): a positive integer (NumPy integers too).
      gradient: ``"likelihood"`` (``jax.grad`` of the log-likelihood) or ``"feature_matching"``
        (not with per-trajectory goals or ``receding``).
      receding, goal_batch_size, checkpoint_every, mesh: as in ``log_likelihood``; with
        ``demos.goals`` each trajectory is conditioned on its own destination (then
        ``History.feature_gap`` comes from ∂LL/∂r = empirical - expected state-action counts).
      key: PRNG key for ``reward_model.init`` and the restarts' starts (default ``PRNGKey(0)``).
      opt_state: optimizer state to resume from (not with ``restarts``).
      progress: show a tqdm progress bar (off by default); it reads "compiling…" until the first
        compiled chunk has run, and its rate and ETA count the chunks after it.
      restarts: K >= 1 starts run as one ``vmap`` of the compiled fit. How they are drawn: start
        0 is the plain fit's start (``params`` or ``reward_model.init(key, ...)``); starts 1..K-1
        add independent ``restart_scale · N(0, 1)`` noise to every parameter entry, from
        ``fold_in(key, 1)`` split once per parameter leaf (so a different ``key`` gives other
        starts, and the noise is isotropic around start 0: pick ``restart_scale`` on the scale
        of the parameters you expect). The start with the smallest final objective (as
        ``History.loss``) is returned; every start is in ``FitResult.restarts``, with
        ``spread`` = max - min of the final objectives, and the starts disagreeing by more than
        ``RESTARTS_RTOL · max(1, |best|)`` warns :class:`RestartsWarning` (eagerly). Use it
        where the objective is not concave (``ziebart2008`` with stochastic dynamics,
        non-linear reward models; see docs/api.md).
      implicit: how derivatives of the result with respect to what enters ``fit`` (``l2``,
        the MDP's arrays, values a reward model closes over) are taken when ``fit`` is traced
        by ``jax.grad`` / ``jax.jvp``. False: through the unrolled optimiser steps (the
        derivative of these ``steps``). True: implicit differentiation at the optimum,
        ``d params*/d h = -H⁻¹ ∂(gradient)/∂h`` with ``H`` the Hessian of the objective at the
        returned parameters (a dense ``[P, P]`` solve: for models of a few hundred parameters);
        exact only when the fit has converged (the gradient there is ~0), and zero with respect
        to ``learning_rate`` and the initial ``params``, which do not move an optimum. None
        (default): True for optimizers whose update runs a ``lax.while_loop`` (the line
        searches of ``optax.lbfgs()``, which reverse mode cannot go through), else False. See
        docs/hyperparameters.md.

    Returns:
      :class:`FitResult` ``(params, reward, history, opt_state, restarts)``.

    Raises:
      ValueError: bad options (``steps``, ``learning_rate``, ``optimizer``, ...),
        demonstrations, features or initial parameters (eagerly, naming where), ``boundary="goal"`` on an MDP without a terminal state, and (eager calls only) a
        loss, gradient or parameter that becomes non-finite, naming the step. Under ``jit`` /
        ``vmap`` the last is reported by ``History.finite`` only.

    Examples:
      >>> import maxent_jax as mj
      >>> from maxent_jax.envs import gridworld
      >>> mdp = gridworld(3)                           # one-hot features: one weight per state
      >>> demos = mj.Demonstrations(                   # three walks to the bottom-right corner
      ...     [[0, 1, 2, 5, 8], [0, 3, 6, 7, 8], [4, 5, 8]], [[1, 1, 2, 2], [2, 2, 1, 1], [1, 2]])
      >>> result = mj.fit(mdp, demos, horizon=4, steps=50, learning_rate=0.1)
      >>> result.params.shape, result.reward.shape, result.history.loss.shape
      ((9,), (9,), (50,))
      >>> bool(result.history.loss[-1] < result.history.loss[0]), bool(result.history.finite.all())
      (True, True)
      >>> int(result.reward.argmax())                  # the demonstrated destination
      8
    """
    steps = checked_steps(steps, "fit")
    optimizer = resolve_optimizer(optimizer, "fit")
    check_learning_rate(learning_rate, "fit")
    if implicit not in (None, True, False):
        raise ValueError(f"fit: implicit must be None, True or False, got {implicit!r}")
    if restarts is not None:
        if isinstance(restarts, bool) or not isinstance(restarts, (int, np.integer)) or restarts < 1:
            raise ValueError(f"restarts must be a positive int or None, got {restarts!r}")
        if opt_state is not None:
            raise ValueError(
                "restarts= starts every run afresh: resume the returned best fit with "
                "params= and opt_state= and no restarts"
            )
        if not (np.isfinite(restart_scale) and restart_scale >= 0):
            raise ValueError(f"restart_scale must be a finite number >= 0, got {restart_scale!r}")
    key = jax.random.PRNGKey(0) if key is None else key
    mdp, demos, kind, reward_model, params, groups, ll_opts = setup(
        mdp,
        demos,
        horizon=horizon,
        method=method,
        boundary=boundary,
        discount=discount,
        reward_model=reward_model,
        params=params,
        gradient=gradient,
        key=key,
        receding=receding,
        goal_batch_size=goal_batch_size,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
    )
    opt = optimizer if optimizer is not None else optax.adam(learning_rate)
    if V.is_concrete(l2) and float(l2) < 0:
        raise ValueError(f"l2 must be >= 0, got {l2}")
    dtype = V.float_dtype()
    static = dict(
        apply_fn=reward_model.apply,
        optimizer=optimizer_key(optimizer),
        horizon=horizon,
        method=method,
        boundary=boundary,
        gradient=gradient,
        kind=kind,
        tol=float(tol),
        max_iterations=int(max_iterations),
        ll_opts=ll_opts,
    )
    no_opt = {k: v for k, v in static.items() if k != "optimizer"}
    lr = jnp.asarray(learning_rate, dtype)
    l2 = jnp.asarray(l2, dtype)
    discount = jnp.asarray(discount, dtype)
    x0 = params

    def optimise(params, opt_state):
        if restarts is not None:
            params = _restart_starts(params, key, int(restarts), float(restart_scale))
            opt_state = jax.vmap(opt.init)(params)
        elif opt_state is None:
            opt_state = opt.init(params)
        return _optimise(
            params,
            opt_state,
            mdp,
            demos,
            lr,
            l2,
            discount,
            groups,
            static,
            no_opt,
            kind=kind,
            gradient=gradient,
            steps=steps,
            progress=progress,
            restarts=restarts,
            reward_model=reward_model,
        )

    traced = not V.is_concrete(params, mdp, demos, lr, l2, discount, opt_state) or bool(
        _tracers_in(reward_model.apply) or (static["optimizer"] is not None and static["optimizer"].tracers)
    )
    if implicit is None:
        implicit = traced and optimizer is not None and _runs_while_loop(opt, static["optimizer"])
    if not (implicit and traced):
        return optimise(params, opt_state)
    # Implicit differentiation at the optimum: the loop runs as custom_root's solve (never
    # differentiated, so a line search's while_loop is no obstacle) and derivatives come from
    # the optimality condition grad(params*) = 0.
    objective = _objective(mdp, demos, discount, l2, groups, **no_opt)

    aux_types = []  # (treedef, dtypes) of the aux, recorded while custom_root traces solve

    def solve(_, guess):
        res = optimise(guess, opt_state)
        leaves, treedef = jax.tree_util.tree_flatten(res)
        aux_types[:] = [treedef, [x.dtype for x in leaves]]
        # custom_root gives its aux tangents of the aux's own dtype, which jax rejects for
        # integer and boolean leaves (opt_state's counters, History.finite): they travel as floats
        return res.params, [x if jnp.issubdtype(x.dtype, jnp.inexact) else x.astype(dtype) for x in leaves]

    def tangent_solve(g, y):
        flat, unravel = ravel_pytree(y)
        hess = jax.jacfwd(lambda v: ravel_pytree(g(unravel(v)))[0])(jnp.zeros_like(flat))
        return unravel(jnp.linalg.solve(hess, flat))

    params_star, leaves = jax.lax.custom_root(lambda p: objective(p)[1], x0, solve, tangent_solve, has_aux=True)
    treedef, dtypes = aux_types
    res = jax.tree_util.tree_unflatten(treedef, [jax.lax.stop_gradient(x).astype(t) for x, t in zip(leaves, dtypes)])
    return res._replace(params=params_star, reward=reward_model.apply(params_star, mdp.features))


def _optimise(
    params,
    opt_state,
    mdp,
    demos,
    lr,
    l2,
    discount,
    groups,
    static,
    no_opt,
    *,
    kind,
    gradient,
    steps,
    progress,
    restarts,
    reward_model,
) -> FitResult:
    """``fit``'s loop over compiled chunks from ``(params, opt_state)`` (with ``restarts``: their
    ``[K]`` starts), and the restarts' final objectives and choice of the best."""
    starts = params
    run = _run if restarts is None else _run_restarts
    chunk = chunking(steps, progress)
    bar = progress_bar(steps, "fit") if progress else None
    histories = []
    try:
        for i in range(steps // chunk):
            params, opt_state, hist = run(
                params, opt_state, mdp, demos, lr, l2, discount, groups, num_steps=chunk, **static
            )
            _raise_if_not_finite(hist, i * chunk)
            histories.append(hist)
            if bar is not None:
                loss = f"{float(jnp.min(hist.loss[..., -1])):.4f}" if V.is_concrete(hist.loss) else None
                chunk_done(bar, i, chunk, loss=loss)
    finally:
        if bar is not None:
            bar.close()
    history = History(*(jnp.concatenate(h, axis=-1) for h in zip(*histories)))
    if restarts is None:
        return FitResult(params, reward_model.apply(params, mdp.features), history, opt_state)
    # A start that went non-finite on the way has no objective to compare, whatever its last
    # parameters evaluate to.
    ok = history.finite.all(axis=-1)
    loss = jnp.where(ok, _final_losses(params, mdp, demos, l2, discount, groups, **no_opt), jnp.nan)
    penalty = 0.5 * l2 * sum(jnp.sum(x.reshape(x.shape[0], -1) ** 2, axis=1) for x in jax.tree_util.tree_leaves(params))
    if kind != "demos":
        ll = None
    elif gradient == "likelihood":
        ll = -(loss - penalty)
    else:  # the loss is the MCE dual: the likelihood is its own pass
        ll = -(
            jnp.where(
                ok,
                _final_losses(params, mdp, demos, l2, discount, groups, **{**no_opt, "gradient": "likelihood"}),
                jnp.nan,
            )
            - penalty
        )
    best = jnp.argmin(jnp.where(jnp.isfinite(loss), loss, jnp.inf))
    pick = functools.partial(jax.tree_util.tree_map, lambda x: x[best])
    best_params = pick(params)
    return FitResult(
        best_params,
        reward_model.apply(best_params, mdp.features),
        pick(history),
        pick(opt_state),
        Restarts(starts, params, history, loss, ll, best, _warn_if_restarts_disagree(loss)),
    )
