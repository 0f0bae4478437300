"""Expert demonstrations: padded state and action arrays with per-trajectory lengths and,
optionally, per-trajectory destinations."""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _validation as V
from maxent_jax._pytree import pytree_dataclass

__all__ = ["Demonstrations"]

Array = jax.Array


def _is_ragged(x) -> bool:
    return isinstance(x, (list, tuple)) and len(x) > 0 and isinstance(x[0], (list, tuple, np.ndarray, jax.Array))


def _pad_ragged(states, actions):
    if len(states) != len(actions):
        raise ValueError(f"got {len(states)} state sequences but {len(actions)} action sequences")
    if len(states) == 0:
        raise ValueError("the demonstration set is empty")
    lengths = []
    for i, (s, a) in enumerate(zip(states, actions)):
        if np.ndim(s) != 1 or np.ndim(a) != 1:
            raise ValueError(f"trajectory {i}: states and actions must be 1-D sequences")
        if len(s) != len(a) + 1:
            raise ValueError(
                f"trajectory {i} has {len(s)} states and {len(a)} actions: it needs one more state than actions"
            )
        lengths.append(len(a))
    N, T = len(states), max(max(lengths), 1)
    S = np.zeros((N, T + 1), dtype=np.int64)
    A_ = np.zeros((N, T), dtype=np.int64)
    for i, (s, a) in enumerate(zip(states, actions)):
        s = V.as_int(np.asarray(s), f"states of trajectory {i}")
        a = V.as_int(np.asarray(a, dtype=np.int64 if len(a) == 0 else None), f"actions of trajectory {i}")
        L = lengths[i]
        S[i, : L + 1] = np.asarray(s)
        S[i, L + 1 :] = S[i, L]
        A_[i, :L] = np.asarray(a)
    return S, A_, np.asarray(lengths)


@pytree_dataclass
class Demonstrations:
    """Padded demonstrations.

    Attributes:
      states: int ``[N, T + 1]``: s_0..s_T of each trajectory (padding repeats the last state).
      actions: int ``[N, T]``: a_0..a_{T-1} (padding is 0).
      lengths: int ``[N]``: number of actions of each trajectory (it has ``lengths + 1`` states).
      goals: int ``[N]``: each trajectory's destination state, or None. With goals, the
        likelihood, ``fit`` and the planners condition each trajectory on its own goal (one
        backward pass per distinct goal; see ``log_likelihood``); without, the MDP's terminal
        states are the goals.

    ``Demonstrations(states_list, actions_list)`` also takes ragged lists of sequences.

    Examples:
      >>> import maxent_jax as mj
      >>> demos = mj.Demonstrations([[0, 1, 2], [0, 3]], [[1, 1], [2]])  # ragged lists
      >>> demos.states.shape, demos.actions.shape      # [N, T + 1], [N, T], padded
      ((2, 3), (2, 2))
      >>> demos.lengths.tolist(), demos.states.tolist()[1]  # padding repeats the last state
      ([2, 1], [0, 3, 3])
      >>> mj.Demonstrations([[0, 1]], [[1, 1]])
      Traceback (most recent call last):
      ...
      ValueError: trajectory 0 has 2 states and 2 actions: it needs one more state than actions
    """

    states: Array
    actions: Array
    lengths: Optional[Array] = None
    goals: Optional[Array] = None

    def __post_init__(self):
        set_ = lambda n, v: object.__setattr__(self, n, v)  # noqa: E731
        if not V.is_concrete(self.states, self.actions, self.lengths, self.goals):
            if self.lengths is None:
                set_("lengths", jnp.full(self.states.shape[0], self.actions.shape[1], jnp.int32))
            return
        if isinstance(self.states, (list, tuple)) and len(self.states) == 0:
            raise ValueError("the demonstration set is empty")
        if _is_ragged(self.states) or _is_ragged(self.actions):
            if self.lengths is not None:
                raise ValueError("lengths must not be given with ragged lists (they are implied)")
            s, a, lengths = _pad_ragged(list(self.states), list(self.actions))
        else:
            s = np.asarray(V.as_int(self.states, "states"))
            a = np.asarray(V.as_int(self.actions, "actions"))
            if s.ndim != 2 or a.ndim != 2:
                raise ValueError(f"states must be [N, T + 1] and actions [N, T], got {s.shape} and {a.shape}")
            if s.shape[0] != a.shape[0] or s.shape[1] != a.shape[1] + 1:
                raise ValueError(
                    f"states {s.shape} and actions {a.shape} disagree: need states [N, T + 1] for actions [N, T]"
                )
            if s.shape[0] == 0:
                raise ValueError("the demonstration set is empty")
            T = a.shape[1]
            if self.lengths is None:
                lengths = np.full(s.shape[0], T)
            else:
                lengths = np.asarray(V.as_int(self.lengths, "lengths"))
                if lengths.shape != (s.shape[0],):
                    raise ValueError(f"lengths must have shape [N] = ({s.shape[0]},), got {lengths.shape}")
                bad = (lengths < 0) | (lengths > T)
                if bad.any():
                    i = int(np.argmax(bad))
                    raise ValueError(f"trajectory {i}: length {lengths[i]} is outside [0, {T}]")
        if self.goals is not None:
            g = np.asarray(V.as_int(self.goals, "goals"))
            if g.shape != (s.shape[0],):
                raise ValueError(f"goals must have shape [N] = ({s.shape[0]},), got {g.shape}")
            set_("goals", jnp.asarray(g, jnp.int32))
        set_("states", jnp.asarray(s, jnp.int32))
        set_("actions", jnp.asarray(a, jnp.int32))
        set_("lengths", jnp.asarray(lengths, jnp.int32))

    # ----------------------------------------------------------------------------------------
    @property
    def num_trajectories(self) -> int:
        return self.states.shape[0]

    def __getitem__(self, index) -> "Demonstrations":
        """The trajectories ``index`` selects (an int, slice, index array or bool mask), goals
        included."""
        if isinstance(index, (int, np.integer)):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        pick = lambda x: None if x is None else x[index]  # noqa: E731
        return self.replace(
            states=pick(self.states), actions=pick(self.actions), lengths=pick(self.lengths), goals=pick(self.goals)
        )

    @property
    def horizon(self) -> int:
        """T: the padded number of actions."""
        return self.actions.shape[1]

    @property
    def step_mask(self) -> Array:
        """bool ``[N, T]``: which steps are real (t < length)."""
        return jnp.arange(self.horizon)[None, :] < self.lengths[:, None]

    def pad_to(self, horizon: int) -> "Demonstrations":
        """The same demonstrations padded to ``horizon`` actions (``horizon >= self.horizon``)."""
        T = self.horizon
        if horizon < T:
            raise ValueError(f"cannot pad demonstrations of horizon {T} down to {horizon}")
        if horizon == T:
            return self
        extra = horizon - T
        s = jnp.concatenate([self.states, jnp.repeat(self.states[:, -1:], extra, axis=1)], axis=1)
        a = jnp.concatenate([self.actions, jnp.zeros((self.num_trajectories, extra), self.actions.dtype)], axis=1)
        return self.replace(states=s, actions=a)

    def initial_distribution(self, num_states: int) -> Array:
        """Empirical distribution of s_0, ``[S]``."""
        counts = jnp.zeros(num_states).at[self.states[:, 0]].add(1.0)
        return (counts / self.num_trajectories).astype(V.float_dtype())

    def feature_counts(self, features) -> Array:
        """Mean over trajectories of Σ_{t < length} f(s_t, a_t): ``[K]``.

        ``features``: ``[S, K]`` (state features of s_t) or ``[S, A, K]``.
        """
        s, a = self.states[:, :-1], self.actions
        f = features[s] if features.ndim == 2 else features[s, a]
        return jnp.sum(jnp.where(self.step_mask[..., None], f, 0.0), axis=(0, 1)) / self.num_trajectories

    def state_action_counts(self, num_states: int, num_actions: int) -> Array:
        """Mean number of visits of each (s, a) per trajectory, ``[S, A]``."""
        w = self.step_mask.astype(V.float_dtype()).reshape(-1)
        counts = jnp.zeros((num_states, num_actions), w.dtype)
        counts = counts.at[self.states[:, :-1].reshape(-1), self.actions.reshape(-1)].add(w)
        return counts / self.num_trajectories

    # ----------------------------------------------------------------------------------------
    def validate(self, mdp, *, horizon: Optional[int] = None) -> "Demonstrations":
        """Check the demonstrations against ``mdp``; raises ``ValueError`` naming trajectory and step.

        Checks state and action ranges, masked actions, steps the dynamics give probability 0,
        trajectories that go on after a terminal state, and lengths beyond ``horizon``. With
        ``goals``: goal indices in range, and a trajectory that reaches its goal before its last
        step and goes on is rejected (the goal absorbs, so the model gives such a route
        probability 0; a route that visits its destination on the way must be cut there or given
        a later destination by the caller, who knows which it is).
        """
        if not V.is_concrete(self, mdp):
            return self
        S, A = mdp.num_states, mdp.num_actions
        s = np.asarray(self.states)
        a = np.asarray(self.actions)
        L = np.asarray(self.lengths)
        N, T = a.shape
        if horizon is not None and int(L.max()) > horizon:
            i = int(np.argmax(L))
            raise ValueError(f"trajectory {i} has {L[i]} steps, more than the horizon {horizon}")
        t_idx = np.arange(T + 1)[None, :]
        valid_s = t_idx <= L[:, None]
        valid_a = t_idx[:, :T] < L[:, None]
        bad = valid_s & ((s < 0) | (s >= S))
        if bad.any():
            i, t = V.first_bad(bad)
            raise ValueError(f"trajectory {i}, step {t}: state {s[i, t]} is out of range [0, {S})")
        bad = valid_a & ((a < 0) | (a >= A))
        if bad.any():
            i, t = V.first_bad(bad)
            raise ValueError(f"trajectory {i}, step {t}: action {a[i, t]} is out of range [0, {A})")
        sc = np.where(valid_s, s, 0)
        ac = np.where(valid_a, a, 0)
        if self.goals is not None:
            g = np.asarray(self.goals)
            bad = (g < 0) | (g >= S)
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(f"trajectory {i}: goal {g[i]} is out of range [0, {S})")
            bad = valid_a & (sc[:, :T] == g[:, None])
            if bad.any():
                i, t = V.first_bad(bad)
                raise ValueError(
                    f"trajectory {i}, step {t}: reaches its goal {g[i]} and goes on (it has length "
                    f"{L[i]}): cut it at step {t} or give it another goal"
                )
        mask = V.np_mask(mdp)
        term = V.np_terminal(mdp)
        bad = valid_a & term[sc[:, :T]]
        if bad.any():
            i, t = V.first_bad(bad)
            raise ValueError(
                f"trajectory {i}, step {t}: state {s[i, t]} is terminal but the trajectory goes on "
                f"(it has length {L[i]})"
            )
        bad = valid_a & ~mask[sc[:, :T], ac]
        if bad.any():
            i, t = V.first_bad(bad)
            raise ValueError(f"trajectory {i}, step {t}: action {a[i, t]} is not available in state {s[i, t]}")
        p = _step_probabilities(mdp, sc[:, :T], ac, sc[:, 1:])
        bad = valid_a & (p <= 0)
        if bad.any():
            i, t = V.first_bad(bad)
            raise ValueError(
                f"trajectory {i}, step {t}: the dynamics give probability 0 to {s[i, t]} --(action {a[i, t]})--> "
                f"{s[i, t + 1]}"
            )
        return self


def _step_probabilities(mdp, s, a, s_next) -> np.ndarray:
    """P(s_next | s, a) elementwise, in NumPy (for validation)."""
    if hasattr(mdp, "transitions"):
        return np.asarray(mdp.transitions)[s, a, s_next]
    succ = np.asarray(mdp.successors)[s, a]  # [..., B]
    prob = np.asarray(mdp.probabilities)[s, a]
    return np.sum(np.where(succ == s_next[..., None], prob, 0.0), axis=-1)
