"""Rolling out policies to sample demonstrations."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from maxent_jax.demonstrations import Demonstrations
from maxent_jax.visitation import _check_policy, _initial

Array = jax.Array


def _sample_next(key, mdp, s, a):
    if hasattr(mdp, "transitions"):
        return jax.random.categorical(key, jnp.log(mdp.transitions[s, a]))
    b = jax.random.categorical(key, jnp.log(mdp.probabilities[s, a]))
    return mdp.successors[s, a, b]


@functools.partial(jax.jit, static_argnames=("num_trajectories",))
def _rollout(key, mdp, policy, d0, *, num_trajectories):
    def one(key):
        k0, key = jax.random.split(key)
        s0 = jax.random.categorical(k0, jnp.log(d0))

        def step(carry, inputs):
            s, done = carry
            k, pi_t = inputs
            ka, ks = jax.random.split(k)
            done = done | mdp.terminal_mask[s]
            a = jax.random.categorical(ka, jnp.log(pi_t[s]))
            s_next = _sample_next(ks, mdp, s, a)
            s_next = jnp.where(done, s, s_next)
            a = jnp.where(done, 0, a)
            return (s_next, done), (s_next, a, ~done)

        keys = jax.random.split(key, policy.shape[0])
        _, (s_rest, a, live) = jax.lax.scan(step, (s0, jnp.array(False)), (keys, policy))
        return jnp.concatenate([s0[None], s_rest]), a, live.sum()

    keys = jax.random.split(key, num_trajectories)
    return jax.vmap(one)(keys)


def sample_demonstrations(key, mdp, policy, *, num_trajectories: int, initial=None) -> Demonstrations:
    """Sample trajectories from a time-indexed policy ``[T, S, A]``.

    Trajectories stop when they reach a terminal state (their ``lengths`` say where).

    Args:
      key: a PRNG key.
      mdp: ``TabularMDP`` or ``SparseMDP``.
      policy: ``[T, S, A]``.
      num_trajectories: N (static).
      initial: ``[S]`` start distribution (default ``mdp.initial``).

    Returns:
      :class:`Demonstrations` with states ``[N, T + 1]`` and actions ``[N, T]``.
    """
    _check_policy(mdp, policy, 3)
    if num_trajectories < 1:
        raise ValueError(f"num_trajectories must be positive, got {num_trajectories}")
    d0 = _initial(mdp, initial)
    s, a, lengths = _rollout(key, mdp, policy, d0, num_trajectories=int(num_trajectories))
    return Demonstrations(s, a, lengths)
