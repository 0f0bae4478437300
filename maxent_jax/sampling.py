"""Rolling out policies to sample demonstrations."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _validation as V
from maxent_jax.demonstrations import Demonstrations

__all__ = ["sample_demonstrations"]

Array = jax.Array


def _sample_next(key, mdp, s, a):
    if hasattr(mdp, "transitions"):
        return jax.random.categorical(key, jnp.log(mdp.transitions[s, a]))
    b = jax.random.categorical(key, jnp.log(mdp.probabilities[s, a]))
    return mdp.successors[s, a, b]


@functools.partial(jax.jit, static_argnames=("num_trajectories", "horizon", "per_trajectory"))
def _rollout(key, mdp, policy, d0, goals=None, *, num_trajectories, horizon, per_trajectory=False):
    def one(key, policy, goal):
        k0, key = jax.random.split(key)
        s0 = jax.random.categorical(k0, jnp.log(d0))
        absorbing = mdp.terminal_mask
        if goal is not None:
            absorbing = absorbing | (jnp.arange(mdp.num_states) == goal)

        def step(carry, inputs):
            s, done = carry
            k, pi_t = inputs
            ka, ks = jax.random.split(k)
            done = done | absorbing[s]
            a = jax.random.categorical(ka, jnp.log(pi_t[s]))
            s_next = _sample_next(ks, mdp, s, a)
            s_next = jnp.where(done, s, s_next)
            a = jnp.where(done, 0, a)
            return (s_next, done), (s_next, a, ~done)

        keys = jax.random.split(key, horizon)
        if policy.ndim == 3:
            body, xs = step, (keys, policy)
        else:  # a stationary policy [S, A] is closed over, not broadcast to [T, S, A]
            body, xs = (lambda c, k: step(c, (k, policy))), keys
        _, (s_rest, a, live) = jax.lax.scan(body, (s0, jnp.array(False)), xs)
        return jnp.concatenate([s0[None], s_rest]), a, live.sum()

    keys = jax.random.split(key, num_trajectories)
    if goals is None:
        return jax.vmap(lambda k: one(k, policy, None))(keys)
    return jax.vmap(one, in_axes=(0, 0 if per_trajectory else None, 0))(keys, policy, goals)


def _check_goal(goal, mdp, num_trajectories):
    """``goal`` as int32 ``[N]`` (or None) and whether it was given per trajectory."""
    if goal is None:
        return None, False
    if not V.is_concrete(goal):
        raise ValueError("sample_demonstrations: goal must be concrete (call it outside jit)")
    g = np.asarray(goal)
    if g.dtype.kind not in "iu" or g.ndim > 1:
        raise ValueError(
            f"sample_demonstrations: goal must be an int or an int array [N], got {g.dtype} of shape {g.shape}"
        )
    if g.ndim == 1 and g.shape != (num_trajectories,):
        raise ValueError(
            f"sample_demonstrations: goal [N] must have N = num_trajectories = "
            f"{num_trajectories} entries, got shape {g.shape}"
        )
    bad = (g < 0) | (g >= mdp.num_states)
    if bad.any():
        i = int(np.argmax(np.atleast_1d(bad)))
        where = f"goal[{i}]" if g.ndim else "goal"
        raise ValueError(
            f"sample_demonstrations: {where} = {np.atleast_1d(g)[i]} is out of range [0, {mdp.num_states})"
        )
    return jnp.broadcast_to(jnp.asarray(g, jnp.int32), (num_trajectories,)), g.ndim == 1


def sample_demonstrations(
    key, mdp, policy, *, num_trajectories: int, initial=None, horizon: int | None = None, goal=None
) -> Demonstrations:
    """Sample trajectories from a time-indexed policy ``[T, S, A]`` or a stationary one ``[S, A]``.

    Trajectories stop when they reach a terminal state (their ``lengths`` say where), and with
    ``goal`` also when they reach their goal.

    Args:
      key: a PRNG key.
      mdp: ``TabularMDP`` or ``SparseMDP``.
      policy: ``[T, S, A]``, or ``[S, A]`` (e.g. an infinite-horizon ``SoftValues.policy``) with
        ``horizon``.
      num_trajectories: N (static).
      initial: ``[S]`` start distribution (default ``mdp.initial``).
      horizon: T, the number of actions per trajectory (static); required with an ``[S, A]``
        policy, and must equal ``policy.shape[0]`` if given with a ``[T, S, A]`` one.
      goal: None, an int, or int ``[N]`` (one per trajectory): the goal absorbs, as
        ``mdp.replace(terminal=mdp.terminal_mask | one_hot(goal))`` would make it, so each
        trajectory ends where it first reaches its goal (a goal-conditioned policy, e.g.
        ``soft_value_iteration(mdp, r, horizon=T, boundary="goal", goal=g).policy``, is uniform
        there and would otherwise run past it). With goals ``[N]`` the policy may also be given
        per trajectory, ``[N, T, S, A]`` (``soft_value_iteration(..., goal=goals).policy``), and
        the returned demonstrations carry ``goals=`` (what the goal-conditioned likelihood and
        ``fit`` read); with an int goal they carry none (score them on the MDP with that goal
        terminal, or pass ``goal=jnp.full(N, g)``).

    Returns:
      :class:`Demonstrations` with states ``[N, T + 1]`` and actions ``[N, T]``.

    Examples:
      >>> import jax, jax.numpy as jnp
      >>> import maxent_jax as mj
      >>> from maxent_jax.envs import gridworld
      >>> terminal = jnp.zeros(9, bool).at[8].set(True)
      >>> mdp = gridworld(3, slip=0.1, terminal=terminal)
      >>> policy = mj.soft_value_iteration(mdp, jnp.zeros(9), horizon=6).policy
      >>> demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, policy, num_trajectories=20)
      >>> demos.states.shape, demos.actions.shape      # [N, T + 1], [N, T]
      ((20, 7), (20, 6))
      >>> # each trajectory has all 6 actions or stopped early at the terminal corner
      >>> bool(((demos.lengths == 6) | (demos.states[:, -1] == 8)).all())
      True
    """
    goals, per_goal = _check_goal(goal, mdp, num_trajectories)
    per_trajectory = per_goal and getattr(policy, "ndim", None) == 4
    if per_trajectory:
        if policy.shape[0] != num_trajectories:
            raise ValueError(
                f"sample_demonstrations: a per-trajectory policy [N, T, S, A] needs "
                f"N = num_trajectories = {num_trajectories}, got {tuple(policy.shape)}"
            )
        if horizon is not None and horizon != policy.shape[1]:
            raise ValueError(f"horizon={horizon} does not match the policy's {policy.shape[1]} steps")
        V.check_policy(mdp, policy[0], 3)
        d0 = V.start_distribution(mdp, initial)
        s, a, lengths = _rollout(
            key,
            mdp,
            policy,
            d0,
            goals,
            num_trajectories=int(num_trajectories),
            horizon=int(policy.shape[1]),
            per_trajectory=True,
        )
        return Demonstrations(s, a, lengths, goals=goals)
    stationary = getattr(policy, "ndim", None) == 2
    if stationary:
        if horizon is None:
            raise ValueError("a stationary policy [S, A] needs horizon= (the number of actions to sample)")
        if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
    V.check_policy(mdp, policy, 2 if stationary else 3)
    if not stationary:
        if horizon is not None and horizon != policy.shape[0]:
            raise ValueError(f"horizon={horizon} does not match the policy's {policy.shape[0]} steps")
        horizon = policy.shape[0]
    if num_trajectories < 1:
        raise ValueError(f"num_trajectories must be positive, got {num_trajectories}")
    d0 = V.start_distribution(mdp, initial)
    s, a, lengths = _rollout(key, mdp, policy, d0, goals, num_trajectories=int(num_trajectories), horizon=int(horizon))
    return Demonstrations(s, a, lengths, goals=goals if per_goal else None)
