"""Reward models: parameters -> a reward array on the MDP's states (or state-actions).

A reward model is a pair of pure functions, ``init(key, features) -> params`` and
``apply(params, features) -> reward``. With state features ``[S, K]`` the reward is ``[S]``; with
state-action features ``[S, A, K]`` it is ``[S, A]``.

The MLP is written in plain JAX (a list of ``(W, b)`` pairs): it is a dozen lines, its parameters
are an ordinary pytree that ``vmap``, ``optax`` and checkpoints handle without a framework, and it
adds no dependency. Use equinox or flax through ``reward_fn`` if you need more.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from maxent_jax import _validation as V
from maxent_jax._linear import linear_apply, linear_bias_apply, linear_bias_init, linear_init

__all__ = ["RewardModel", "linear_reward", "mlp_reward"]

Array = jax.Array


class RewardModel(NamedTuple):
    """``init(key, features) -> params`` and ``apply(params, features) -> reward``."""

    init: Callable
    apply: Callable


_LINEAR = RewardModel(linear_init, linear_apply)
_LINEAR_BIAS = RewardModel(linear_bias_init, linear_bias_apply)


def linear_reward(bias: bool = False) -> RewardModel:
    """r = features @ θ with θ ``[K]`` initialised at 0 (Ziebart 2008).

    ``bias=True``: r = features @ w + b with params ``(w [K], b [])``, both initialised at 0
    (imitation's ``BasicRewardNet(hid_sizes=[])``, a linear layer with a bias). A constant shift
    of the reward changes no soft-optimal policy unless some paths stop early (terminal states,
    dead ends, ``boundary="goal"``, per-trajectory goals). Where it cannot change ``fit``'s
    objective (none of those, and for the MCE dual of ``gradient="feature_matching"`` also
    demonstrated counts of full mass: every trajectory T decisions long, or an occupancy summing
    to Σ_t γ^t over its rows; the dual of a state occupancy ``[S]`` also with terminal states and
    ``boundary="goal"``, since it counts an absorbed state at every row it sits in), ``fit`` and
    ``loss_and_grad`` give the bias exactly zero gradient
    (``stop_gradient``; its L2 term is kept), so it stays at its start under any optimizer:
    computed, its gradient would be float rounding noise, which Adam scales to full-size steps.

    Examples:
      >>> import jax, jax.numpy as jnp
      >>> import maxent_jax as mj
      >>> features = jnp.eye(3)                        # [S, K]
      >>> model = mj.linear_reward()
      >>> theta = model.init(jax.random.PRNGKey(0), features)
      >>> theta.tolist()                               # initialised at 0
      [0.0, 0.0, 0.0]
      >>> model.apply(jnp.array([1.0, -2.0, 0.5]), features).tolist()  # features @ theta
      [1.0, -2.0, 0.5]
      >>> w, b = mj.linear_reward(bias=True).init(jax.random.PRNGKey(0), features)
      >>> w.shape, b.shape
      ((3,), ())
    """
    return _LINEAR_BIAS if bias else _LINEAR


def mlp_reward(hidden_sizes: Sequence[int] = (32, 32), activation: Callable = jax.nn.relu) -> RewardModel:
    """Deep MaxEnt IRL (Wulfmeier et al. 2016): an MLP from features ``[..., K]`` to a scalar.

    Weights use LeCun-normal initialisation; the output layer starts at zero so the initial
    reward is 0 everywhere (the same starting point as the linear model).
    """
    return _mlp_reward(tuple(int(h) for h in hidden_sizes), activation)


@functools.lru_cache(maxsize=None)  # one object per configuration, so fit's jit cache hits
def _mlp_reward(hidden_sizes: tuple, activation: Callable) -> RewardModel:

    def init(key, features):
        sizes = (features.shape[-1],) + hidden_sizes
        keys = jax.random.split(key, len(hidden_sizes))
        dtype = V.float_dtype()
        params = []
        for k, (n_in, n_out) in zip(keys, zip(sizes[:-1], sizes[1:])):
            w = jax.random.normal(k, (n_in, n_out), dtype) / jnp.sqrt(n_in)
            params.append((w, jnp.zeros(n_out, dtype)))
        params.append((jnp.zeros((sizes[-1], 1), dtype), jnp.zeros(1, dtype)))
        return params

    def apply(params, features):
        h = features if jnp.issubdtype(features.dtype, jnp.floating) else features.astype(V.float_dtype())
        for w, b in params[:-1]:
            h = activation(h @ w + b)
        w, b = params[-1]
        return (h @ w + b)[..., 0]

    return RewardModel(init, apply)
