"""Gymnasium toy_text transition tables (``env.unwrapped.P``) as plain NumPy arrays.

This module sits below :mod:`maxent_jax.mdp` and imports nothing from maxent_jax, so that both
``TabularMDP.from_gymnasium`` and the adapter :mod:`maxent_jax.envs.toy_text` can use it without
an import cycle (the adapter imports the core, the core never imports the adapter). The rules of
the conversion are in :mod:`maxent_jax.envs.toy_text`'s docstring.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

FEATURE_KINDS = ("outcomes", "state", "state_action")
_MAX_ONE_HOT = 20_000_000  # entries of a one-hot feature array before we refuse to build it


class ToyTextArrays(NamedTuple):
    """The model of a toy_text environment before it becomes a ``TabularMDP``.

    transitions ``[S, A, S]``, initial ``[S]``, features ``[S, A, K]``, terminal bool ``[S]``,
    reward ``[S, A]``, reward_weights ``[K]`` or None, terminal_index int ``[S_env]``, horizon
    (``max_episode_steps`` or None), feature_names (one per feature).
    """

    transitions: np.ndarray
    initial: np.ndarray
    features: np.ndarray
    terminal: np.ndarray
    reward: np.ndarray
    reward_weights: Optional[np.ndarray]
    terminal_index: np.ndarray
    horizon: Optional[int]
    feature_names: tuple


def _unwrapped(env):
    u = getattr(env, "unwrapped", env)
    P = getattr(u, "P", None)
    if not isinstance(P, dict):
        raise ValueError(
            f"env must be a gymnasium toy_text environment with a transition table "
            f"env.unwrapped.P, got {type(u).__name__}"
        )
    for space in ("observation_space", "action_space"):
        n = getattr(getattr(u, space, None), "n", None)
        if n is None:
            raise ValueError(f"env.{space} must be gymnasium.spaces.Discrete")
    if getattr(u, "fickle_passenger", False):
        raise ValueError(
            "Taxi with fickle_passenger=True changes the destination inside step(), which "
            "env.unwrapped.P does not describe: build the MDP with fickle_passenger=False"
        )
    return u


def _parse(u):
    """Accumulated outcomes: ``P [S, A, S]``, ``R [S, A]`` (Σ p r), ``done [S, A, S]`` probability
    of terminating transitions, the reward values and ``Pv [S, A, V]`` probability of each."""
    S, A = int(u.observation_space.n), int(u.action_space.n)
    P = np.zeros((S, A, S))
    done = np.zeros((S, A, S))
    entries = []
    for s in range(S):
        if s not in u.P:
            raise ValueError(f"env.unwrapped.P has no entry for state {s}")
        for a in range(A):
            outcomes = u.P[s].get(a)
            if not outcomes:
                raise ValueError(f"env.unwrapped.P[{s}][{a}] is empty")
            for k, outcome in enumerate(outcomes):
                if len(outcome) != 4:
                    raise ValueError(
                        f"env.unwrapped.P[{s}][{a}][{k}] must be (probability, next_state, reward, "
                        f"terminated), got {outcome!r}"
                    )
                p, s2, r, term = outcome
                p, s2, r = float(p), int(s2), float(r)
                if not (0 <= s2 < S) or not np.isfinite(p) or p < 0 or not np.isfinite(r):
                    raise ValueError(f"env.unwrapped.P[{s}][{a}][{k}] = {outcome!r} is invalid")
                if p == 0:
                    continue
                P[s, a, s2] += p  # duplicates add up
                if term:
                    done[s, a, s2] += p
                entries.append((s, a, s2, p, r, bool(term)))
    sums = P.sum(-1)
    bad = np.abs(sums - 1) > 1e-6
    if bad.any():
        s, a = np.argwhere(bad)[0]
        raise ValueError(f"env.unwrapped.P[{s}][{a}] probabilities sum to {sums[s, a]}, not 1")
    return S, A, P, done, entries


def toy_text_arrays(env, *, features: str = "outcomes") -> ToyTextArrays:
    """The arrays of a toy_text environment's model (rules: ``maxent_jax.envs.toy_text``)."""
    if features not in FEATURE_KINDS:
        raise ValueError(f"features must be one of {FEATURE_KINDS}, got {features!r}")
    u = _unwrapped(env)
    S, A, P, done, entries = _parse(u)
    initial = np.asarray(getattr(u, "initial_state_distrib", np.full(S, 1.0 / S)), dtype=np.float64)
    if initial.shape != (S,):
        raise ValueError(f"env.unwrapped.initial_state_distrib must have shape ({S},)")

    # Terminal states: entered by a terminating transition. Iterate because a transition out of a
    # terminal state does not count (it never happens).
    entered_done = done.sum(axis=(0, 1)) > 0
    term = entered_done.copy()
    # A terminal state also entered without termination from a live state, or a start state,
    # needs a separate absorbing copy for its terminating entries.
    # Only transitions out of live states reachable from the start count (Taxi's unreachable
    # "passenger already at the destination" states move into its drop-off states).
    cont = ((P - done) > 1e-12).any(axis=1)  # [S, S]: non-terminating successors
    split = np.zeros(S, bool)
    while True:  # a split state acts, so its own transitions count too: iterate to a fixed point
        live = ~term | split
        reach = (initial > 0) & live
        while True:
            nxt = reach | (cont[reach & live].any(axis=0) & live)
            if (nxt == reach).all():
                break
            reach = nxt
        entered_live = cont[reach].any(axis=0)
        new_split = term & (entered_live | (initial > 0))
        if (new_split == split).all():
            break
        split = new_split
    copies = np.flatnonzero(split)
    S_model = S + copies.size
    terminal_index = np.full(S, -1, dtype=np.int64)
    terminal_index[term] = np.flatnonzero(term)
    terminal_index[copies] = S + np.arange(copies.size)
    term_model = np.zeros(S_model, bool)
    term_model[terminal_index[term]] = True
    acting = ~term_model[:S]  # original states that take decisions
    acting[copies] = True

    T = np.zeros((S_model, A, S_model))
    R = np.zeros((S_model, A))
    values = sorted({r for (s, a, s2, p, r, d) in entries if acting[s]})
    vidx = {v: k for k, v in enumerate(values)}
    Pv = np.zeros((S_model, A, len(values)))
    for s, a, s2, p, r, d in entries:
        if not acting[s]:
            continue
        # (a non-terminating move into a terminal state only happens from unreachable states)
        dst = terminal_index[s2] if d else s2
        T[s, a, dst] += p
        R[s, a] += p * r
        Pv[s, a, vidx[r]] += p
    for s in np.flatnonzero(term_model):
        T[s, :, s] = 1.0  # absorbing
    init_model = np.concatenate([initial, np.zeros(copies.size)])

    if features == "outcomes":
        feats = Pv
        weights = np.asarray(values, dtype=np.float64)
        names = tuple(f"P(reward={v:g})" for v in values)
    else:
        K = S_model if features == "state" else S_model * A
        if S_model * A * K > _MAX_ONE_HOT:
            raise ValueError(f"{features!r} features would need {S_model * A * K} entries; use 'outcomes'")
        if features == "state":
            feats = np.broadcast_to(np.eye(S_model)[:, None, :], (S_model, A, S_model)).copy()
            names = tuple(f"state {s}" for s in range(S_model))
        else:
            feats = np.eye(S_model * A).reshape(S_model, A, S_model * A)
            names = tuple(f"state {s} action {a}" for s in range(S_model) for a in range(A))
        feats[term_model] = 0.0
        weights = None
    spec = getattr(env, "spec", None)
    horizon = getattr(spec, "max_episode_steps", None)
    return ToyTextArrays(T, init_model, feats, term_model, R, weights, terminal_index, horizon, names)
