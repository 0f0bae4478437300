"""``fit``'s compiled loop for K fits that share one MDP and one set of demonstrations
(``fit(restarts=K)``, a single-MDP ``sweep``), on the explicit-batch kernels of
:mod:`maxent_jax.batched` instead of a ``jax.vmap`` of the single fit.

Same objective, gradient, optimizer and history as ``K`` separate fits (tests/test_train.py and
tests/test_sweep.py hold them against separate fits at 1e-10 in float64): only the layout of the
work differs. The per-element optimizer updates are a ``jax.vmap`` of the optimizer's own update
(its state is a pytree of per-element leaves); everything is ordinary JAX code, so ``grad`` /
``jvp`` through a batched fit work as through a single one.

Covered: ``Demonstrations`` (no per-trajectory goals), ``gradient="likelihood"``, a finite
horizon, not ``receding``, no ``mesh``, and optimizers that take only (grads, state, params);
everything else runs as ``jax.vmap`` of the single fit (:func:`covers`).
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import optax

from maxent_jax import likelihood as L
from maxent_jax._batch_kernels import log_probs_batch, soft_batch
from maxent_jax._fit_loop import unwrap
from maxent_jax._forward_pass import forward_batched
from maxent_jax.planning import reward_to_sa

Array = jax.Array


def covers(*, kind, groups, horizon, gradient, optimizer, ll_opts) -> bool:
    """Whether the batched loop serves this configuration (else: ``jax.vmap`` of the fit)."""
    optimizer = unwrap(optimizer)
    opts = dict(ll_opts)
    return (
        kind == "demos"
        and groups is None
        and horizon is not None
        and gradient == "likelihood"
        and not opts.get("receding")
        and opts.get("mesh") is None
        and not isinstance(optimizer, optax.GradientTransformationExtraArgs)
    )


def objective(mdp, demos, emp, discount, l2, scale, *, apply_fn, horizon, method, boundary, max_iterations, every):
    """``P -> (loss [K], grads, feature_gap [K])`` for parameters ``P`` with a leading ``[K]``: the
    per-element ``train._objective`` (likelihood gradient) of K fits at once. ``emp``: the
    demonstrations' discounted state-action counts ``[S, A]`` (``_fit_setup.empirical_sa``); ``l2``
    and ``scale`` (a reward multiplier, 1 / temperature in sweeps) are scalars or ``[K]``."""
    S = mdp.num_states
    d0 = demos.initial_distribution(S)
    f = None if mdp.features is None else mdp.state_action_features
    w = discount ** jnp.arange(horizon)

    def rewards(P):
        K = jax.tree_util.tree_leaves(P)[0].shape[0]
        c = jnp.broadcast_to(scale, (K,))
        return jax.vmap(lambda p, c: reward_to_sa(mdp, apply_fn(p, mdp.features) * c))(P, c)

    def losses(P):
        K = jax.tree_util.tree_leaves(P)[0].shape[0]
        R = rewards(P)
        g = jnp.broadcast_to(discount, (K,))
        lp = log_probs_batch(
            mdp,
            R,
            g,
            demos,
            horizon=horizon,
            method=method,
            boundary=boundary,
            every=every,
            max_iterations=max_iterations,
            stacked=False,
            demos_stacked=False,
        )
        sq = sum(jnp.sum(x.reshape(K, -1) ** 2, axis=1) for x in jax.tree_util.tree_leaves(P))
        loss = -jnp.mean(lp, axis=-1) + 0.5 * jnp.broadcast_to(l2, (K,)) * sq
        return jnp.sum(loss), (loss, R)

    def fn(P):
        (_, (loss, R)), grads = jax.value_and_grad(losses, has_aux=True)(P)
        K = loss.shape[0]
        g = jnp.broadcast_to(discount, (K,))
        sv = soft_batch(
            mdp,
            jax.lax.stop_gradient(R),
            g,
            horizon=horizon,
            method=method,
            boundary=boundary,
            max_iterations=max_iterations,
            stacked=False,
        )
        d_as = forward_batched(mdp, sv.policy, jnp.broadcast_to(d0, (K, S)))[1]
        diff = emp - jnp.einsum("t,ktsa->ksa", w, d_as)
        if f is not None:
            gap = jax.vmap(lambda d: jnp.linalg.norm(jnp.tensordot(d, f, axes=2)))(diff)
        else:
            gap = jnp.sum(jnp.abs(diff), axis=(1, 2))
        return loss, grads, gap

    return fn


def _all_finite(tree) -> Array:
    """Per element of the leading axis: every entry of every leaf finite, ``[K]``."""
    leaves = jax.tree_util.tree_leaves(tree)
    K = leaves[0].shape[0]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x.reshape(K, -1)), axis=1) for x in leaves]), axis=0)


@functools.partial(
    jax.jit,
    static_argnames=("apply_fn", "optimizer", "horizon", "method", "boundary", "num_steps", "max_iterations", "every"),
)
def run(
    params,
    opt_state,
    mdp,
    demos,
    emp,
    learning_rate,
    l2,
    discount,
    scale,
    *,
    apply_fn,
    optimizer,
    horizon,
    method,
    boundary,
    num_steps,
    max_iterations,
    every,
):
    """``num_steps`` steps of K fits: ``(params, opt_state, (loss, grad_norm, feature_gap,
    finite))`` with ``[K]`` / ``[K, steps]`` leaves (``train.History``'s fields), as ``jax.vmap``
    of ``train._run`` gives them. ``learning_rate`` scalar or ``[K]``; ``emp`` as in
    :func:`objective`."""
    obj = objective(
        mdp,
        demos,
        emp,
        discount,
        l2,
        scale,
        apply_fn=apply_fn,
        horizon=horizon,
        method=method,
        boundary=boundary,
        max_iterations=max_iterations,
        every=every,
    )
    K = jax.tree_util.tree_leaves(params)[0].shape[0]
    lr = jnp.broadcast_to(learning_rate, (K,))

    def update(g, s, p, lr):
        opt = unwrap(optimizer) if optimizer is not None else optax.adam(lr)
        return opt.update(g, s, p)

    def step(carry, _):
        P, state = carry
        loss, grads, gap = obj(P)
        # as train._run: a non-finite reward's loss is NaN, whatever the engine returns
        reward_ok = _all_finite(jax.vmap(lambda p: apply_fn(p, mdp.features))(P))
        loss = jnp.where(_all_finite(P) & reward_ok, loss, jnp.nan)
        updates, state = jax.vmap(update)(grads, state, P, lr)
        P_new = optax.apply_updates(P, updates)
        finite = jnp.isfinite(loss) & _all_finite(grads) & _all_finite(P_new)
        return (P_new, state), (loss, jax.vmap(optax.tree.norm)(grads), gap, finite)

    (params, opt_state), hist = jax.lax.scan(step, (params, opt_state), None, length=num_steps)
    return params, opt_state, tuple(h.T for h in hist)


def every_of(horizon: int, ll_opts, mdp) -> Optional[int]:
    """The rematerialisation segment the single fit on ``mdp`` would use."""
    return L.segment_length(horizon, dict(ll_opts).get("checkpoint_every", "auto"), mdp)
