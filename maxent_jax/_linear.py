"""The functions of the linear reward models (:func:`maxent_jax.linear_reward`): ``fit``, its
checks and ``standard_errors`` recognise these models by their ``apply``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from maxent_jax import _validation as V


def linear_init(key, features):
    """θ ``[K]`` at 0."""
    del key
    # Floating features keep their dtype; integer or boolean ones get the float dtype, as
    # jax.grad needs inexact parameters.
    dtype = features.dtype if jnp.issubdtype(features.dtype, jnp.floating) else V.float_dtype()
    return jnp.zeros(features.shape[-1], dtype)


def linear_apply(params, features):
    """features @ θ."""
    if not jnp.issubdtype(features.dtype, jnp.floating):
        features = features.astype(params.dtype)
    return features @ params


def linear_bias_init(key, features):
    """``(w [K], b [])`` at 0."""
    w = linear_init(key, features)
    return (w, jnp.zeros((), w.dtype))


def linear_bias_apply(params, features):
    """features @ w + b."""
    w, b = params
    return linear_apply(w, features) + b


def linear_bias_inert_apply(params, features):
    """:func:`linear_bias_apply` whose bias gets exactly zero gradient: what ``fit`` uses where
    a constant shift of the reward cannot change its objective (``_fit_setup.bias_is_inert``)."""
    w, b = params
    return linear_apply(w, features) + jax.lax.stop_gradient(b)
