"""MDPs without a reward: dense ``TabularMDP`` and sparse ``SparseMDP``.

Both are pytrees whose sizes come from their arrays' shapes, so a batch of MDPs of one shape is
just a pytree with a leading axis (``jax.vmap`` over it). The planners only ever touch an MDP
through three linear maps, which each class implements in its own storage format:

* ``expected_next(v)``      ``[S] -> [S, A]``   Σ_s' P(s'|s,a) v(s')          (causal backup)
* ``log_expected_next(lz)`` ``[S] -> [S, A]``   log Σ_s' P(s'|s,a) exp(lz(s')) (Ziebart 2008 backup)
* ``push_forward(d)``       ``[S, A] -> [S]``   Σ_{s,a} d(s,a) P(s'|s,a)       (visitation step)

Inside their ``lax.scan`` loops the planners use the same maps on *action planes*: ``[A, S]``
arrays, one contiguous ``[S]`` vector per action (``mdp.planes()``). XLA:CPU runs elementwise work
and gathers on contiguous ``[S]`` vectors several times faster than on an ``[S, A]`` array with a
short minor axis (see benchmarks/HISTORY.md); the public ``[S, A]`` shapes are transposes taken
once, outside the loops.

The dense form costs O(S²·A) per call, the sparse form O(S·A·B).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _validation as V
from maxent_jax._planes import DensePlanes, Planes, SparsePlanes
from maxent_jax._planes import (  # re-exported: importable from here
    log_probabilities as log_probabilities,
    logsumexp_list as logsumexp_list,
    logsumexp_planes as logsumexp_planes,
    max_exps_and_total as max_exps_and_total,
    opaque as opaque,
)
from maxent_jax._pytree import pytree_dataclass

__all__ = ["SparseMDP", "TabularMDP"]

Array = jax.Array

_ROW_ATOL = 1e-4  # float32 rows of thousands of entries sum to 1 within ~1e-6; be lenient
# Backups run per action (one array [S] each) from this many state-action pairs on, on stacked
# [A, S] planes below it. Per action is what fuses at scale (the 300,000-segment city's gradient
# step, one destination: 2.4-2.5 -> 1.7-1.8 s wall; benchmarks/HISTORY.md); on small MDPs
# the run time is fixed costs and the per-action program compiles 1.3-1.8x slower
# (benchmarks/compile_times.py). Around 2^16 the two are close (peers.py's sparse MDPs, B = 4,
# T = 50, benchmarks/HISTORY.md): at S = 4096 the planes' gradient was faster (31 vs
# 34-39 ms), at S = 16,384 (2^16 pairs) the per-action pass was (52-54 vs 59-64 ms).
PER_ACTION_MIN_ELEMENTS = 1 << 16


def backs_up_per_action(mdp) -> bool:
    """Whether ``mdp``'s backups run per action (S·A >= ``PER_ACTION_MIN_ELEMENTS``)."""
    return int(mdp.num_states) * int(mdp.num_actions) >= PER_ACTION_MIN_ELEMENTS


class _MDPBase:
    """Fields and checks shared by the dense and the sparse MDP."""

    initial: Array
    features: Optional[Array]
    terminal: Optional[Array]
    action_mask: Optional[Array]

    @property
    def num_states(self) -> int:
        return self.initial.shape[-1]

    @property
    def num_features(self) -> int:
        if self.features is None:
            raise ValueError("this MDP has no features")
        return self.features.shape[-1]

    @property
    def mask(self) -> Array:
        """Action mask ``[S, A]`` (all True when none was given)."""
        if self.action_mask is None:
            return jnp.ones((self.num_states, self.num_actions), dtype=bool)
        return self.action_mask

    @property
    def terminal_mask(self) -> Array:
        """Terminal (absorbing) states ``[S]`` (all False when none was given)."""
        if self.terminal is None:
            return jnp.zeros((self.num_states,), dtype=bool)
        return self.terminal

    @property
    def state_action_features(self) -> Array:
        """Features broadcast to ``[S, A, K]``."""
        f = self.features
        if f is None:
            raise ValueError("this MDP has no features")
        if f.ndim == 2:
            return jnp.broadcast_to(f[:, None, :], (f.shape[0], self.num_actions, f.shape[1]))
        return f

    def _validate_common(self) -> None:
        S, A = self.num_states, self.num_actions
        V.check_ndim(self.initial, "initial", (1,), "[S]")
        V.check_distribution(self.initial, "initial")
        if self.features is not None:
            f = self.features
            if f.ndim == 2:
                V.check_shape(f.shape[:1], "features (leading axis)", (S,), "[S]")
                V.check_finite(f, "features", ("state", "feature"))
            elif f.ndim == 3:
                V.check_shape(f.shape[:2], "features (leading axes)", (S, A), "[S, A]")
                V.check_finite(f, "features", ("state", "action", "feature"))
            else:
                raise ValueError(f"features must have shape [S, K] or [S, A, K], got {tuple(f.shape)}")
        if self.terminal is not None:
            V.check_shape(self.terminal.shape, "terminal", (S,), "[S]")
        if self.action_mask is not None:
            V.check_shape(self.action_mask.shape, "action_mask", (S, A), "[S, A]")
        # A state with no valid action that is not terminal is a dead end: every path into it
        # before the horizon has probability 0 (docs/api.md), so it needs no check here.

    def _check_rows(self, row_sums: np.ndarray) -> None:
        mask = V.np_mask(self)
        bad = mask & (np.abs(row_sums - 1.0) > _ROW_ATOL)
        if bad.any():
            s, a = V.first_bad(bad)
            raise ValueError(f"transition probabilities of state {s}, action {a} sum to {row_sums[s, a]:.8g}, not 1")


@pytree_dataclass
class TabularMDP(_MDPBase):
    """A finite MDP with dense dynamics.

    Attributes:
      transitions: ``[S, A, S]`` with ``transitions[s, a, s'] = P(s'|s, a)``.
      initial: ``[S]`` initial state distribution.
      features: ``[S, K]`` state features or ``[S, A, K]`` state-action features, or None.
      terminal: bool ``[S]``: absorbing goal states (no decision, no reward once reached), or None.
      action_mask: bool ``[S, A]``: valid actions, or None (all valid). Rows of masked actions
        may be anything (all zeros included).

    Examples:
      >>> import numpy as np
      >>> import maxent_jax as mj
      >>> P = np.zeros((3, 2, 3))                      # a ring of 3 states
      >>> P[:, 0] = np.eye(3)                          # action 0: stay
      >>> P[:, 1] = np.roll(np.eye(3), 1, axis=1)      # action 1: move to s + 1 (mod 3)
      >>> mdp = mj.TabularMDP(P, initial=np.array([1.0, 0.0, 0.0]), features=np.eye(3))
      >>> mdp.num_states, mdp.num_actions, mdp.num_features
      (3, 2, 3)
      >>> mj.TabularMDP(0.5 * P, initial=np.ones(3) / 3)
      Traceback (most recent call last):
      ...
      ValueError: transition probabilities of state 0, action 0 sum to 0.5, not 1
    """

    transitions: Array
    initial: Array
    features: Optional[Array] = None
    terminal: Optional[Array] = None
    action_mask: Optional[Array] = None

    def __post_init__(self):
        set_ = lambda n, v: object.__setattr__(self, n, v)  # noqa: E731 (frozen dataclass)
        set_("transitions", V.as_float(self.transitions, "transitions"))
        set_("initial", V.as_float(self.initial, "initial"))
        set_("features", V.as_float(self.features, "features"))
        set_("terminal", V.as_bool(self.terminal, "terminal"))
        set_("action_mask", V.as_bool(self.action_mask, "action_mask"))
        if V.is_concrete(self):
            self.validate()

    @property
    def num_actions(self) -> int:
        return self.transitions.shape[-2]

    def validate(self) -> "TabularMDP":
        """Eager checks; raises ``ValueError`` naming the offending state and action."""
        P = self.transitions
        V.check_ndim(P, "transitions", (3,), "[S, A, S]")
        S = P.shape[0]
        if P.shape[2] != S:
            raise ValueError(f"transitions must have shape [S, A, S], got {tuple(P.shape)}")
        V.check_shape(self.initial.shape, "initial", (S,), "[S] (S from transitions)")
        self._validate_common()
        V.check_finite(P, "transitions", ("state", "action", "next state"))
        Pn = np.asarray(P, dtype=np.float64)
        if (Pn < 0).any():
            s, a, t = V.first_bad(Pn < 0)
            raise ValueError(
                f"transitions has a negative probability ({Pn[s, a, t]}) at state {s}, action {a}, next state {t}"
            )
        self._check_rows(Pn.sum(-1))
        return self

    # -- the three linear maps -------------------------------------------------------------
    def planes(self, *, forward_copy: bool = False) -> Planes:
        """The linear maps on action planes ``[A, S]`` (what the planners' loops use).

        ``forward_copy``: keep a transposed copy of P so that ``push_forward`` runs as a
        matrix-vector product (faster on CPU, twice the memory while the planes live).
        """
        return DensePlanes(self, backs_up_per_action(self), forward_copy)

    def expected_next(self, v: Array) -> Array:
        """``[S] -> [S, A]``: Σ_s' P(s'|s,a) v(s')."""
        return self.transitions @ v

    def log_expected_next(self, log_z: Array) -> Array:
        """``[S] -> [S, A]``: log Σ_s' P(s'|s,a) exp(log_z(s')), computed in log space."""
        return self.planes().log_expected_next(log_z).T

    def push_forward(self, d_sa: Array) -> Array:
        """``[S, A] -> [S]``: Σ_{s,a} d(s,a) P(s'|s,a)."""
        return self.planes().push_forward(d_sa.T)

    # -- conversions ---------------------------------------------------------------------
    @classmethod
    def from_gymnasium(cls, env, **kwargs) -> "TabularMDP":
        """Build from a gymnasium toy_text environment (see ``maxent_jax.envs.toy_text``).

        Reads the arrays through :mod:`maxent_jax._gymnasium`, which sits below this module:
        the adapter ``envs.toy_text`` imports the core, never the reverse.
        """
        from maxent_jax._gymnasium import toy_text_arrays

        x = toy_text_arrays(env, **kwargs)
        return cls(x.transitions, x.initial, features=x.features, terminal=x.terminal)

    def to_sparse(self) -> "SparseMDP":
        return SparseMDP.from_dense(self)


@pytree_dataclass
class SparseMDP(_MDPBase):
    """A finite MDP with at most B successors per (state, action).

    Attributes:
      successors: int ``[S, A, B]`` next-state indices.
      probabilities: ``[S, A, B]``: ``P(successors[s, a, b] | s, a)``; padding entries are 0.
        Duplicate successors are allowed (their probabilities add up).
      initial: ``[S]`` initial state distribution.
      action_mask: bool ``[S, A]`` valid actions (states with fewer actions), or None.
      features: ``[S, K]`` or ``[S, A, K]``, or None.
      terminal: bool ``[S]`` absorbing goal states, or None.

    B = 1 is a deterministic graph (road networks). Every operation costs O(S·A·B).

    Examples:
      >>> import numpy as np
      >>> import maxent_jax as mj
      >>> successors = np.array([[[0], [1]], [[1], [2]], [[2], [0]]])  # [S, A, B]: the ring again
      >>> mdp = mj.SparseMDP(successors, np.ones((3, 2, 1)), initial=np.array([1.0, 0.0, 0.0]))
      >>> mdp.num_states, mdp.num_actions
      (3, 2)
      >>> mdp.to_dense().transitions.shape             # [S, A, S]
      (3, 2, 3)
      >>> back = mj.SparseMDP.from_dense(mdp.to_dense())
      >>> bool((back.to_dense().transitions == mdp.to_dense().transitions).all())
      True
    """

    successors: Array
    probabilities: Array
    initial: Array
    action_mask: Optional[Array] = None
    features: Optional[Array] = None
    terminal: Optional[Array] = None

    def __post_init__(self):
        set_ = lambda n, v: object.__setattr__(self, n, v)  # noqa: E731
        set_("successors", V.as_int(self.successors, "successors"))
        set_("probabilities", V.as_float(self.probabilities, "probabilities"))
        set_("initial", V.as_float(self.initial, "initial"))
        set_("action_mask", V.as_bool(self.action_mask, "action_mask"))
        set_("features", V.as_float(self.features, "features"))
        set_("terminal", V.as_bool(self.terminal, "terminal"))
        if V.is_concrete(self):
            self.validate()

    @property
    def num_actions(self) -> int:
        return self.successors.shape[-2]

    @property
    def num_successors(self) -> int:
        return self.successors.shape[-1]

    def validate(self) -> "SparseMDP":
        """Eager checks; raises ``ValueError`` naming the offending state and action."""
        succ, prob = self.successors, self.probabilities
        V.check_ndim(succ, "successors", (3,), "[S, A, B]")
        if tuple(prob.shape) != tuple(succ.shape):
            raise ValueError(
                f"probabilities must have the shape of successors {tuple(succ.shape)}, got {tuple(prob.shape)}"
            )
        S = succ.shape[0]
        V.check_shape(self.initial.shape, "initial", (S,), "[S] (S from successors)")
        self._validate_common()
        sn = np.asarray(succ)
        bad = (sn < 0) | (sn >= S)
        if bad.any():
            s, a, b = V.first_bad(bad)
            raise ValueError(
                f"successors[{s}, {a}, {b}] = {sn[s, a, b]} is out of range [0, {S}) (state {s}, action {a})"
            )
        V.check_finite(prob, "probabilities", ("state", "action", "successor"))
        pn = np.asarray(prob, dtype=np.float64)
        if (pn < 0).any():
            s, a, b = V.first_bad(pn < 0)
            raise ValueError(f"probabilities has a negative entry ({pn[s, a, b]}) at state {s}, action {a}")
        self._check_rows(pn.sum(-1))
        return self

    # -- the three linear maps -------------------------------------------------------------
    def planes(self, *, forward_copy: bool = False) -> Planes:
        """The linear maps on action planes ``[A, S]`` (what the planners' loops use).

        ``forward_copy`` is accepted for symmetry with ``TabularMDP.planes`` and ignored.
        """
        del forward_copy
        return SparsePlanes(self, backs_up_per_action(self))

    def expected_next(self, v: Array) -> Array:
        """``[S] -> [S, A]``: Σ_b P_b v(successor_b), a gather."""
        return self.planes().expected_next(v).T

    def log_expected_next(self, log_z: Array) -> Array:
        """``[S] -> [S, A]``: log Σ_b P_b exp(log_z(successor_b)), in log space."""
        return self.planes().log_expected_next(log_z).T

    def push_forward(self, d_sa: Array) -> Array:
        """``[S, A] -> [S]``: Σ_{s,a} d(s,a) P(s'|s,a), a scatter-add."""
        return self.planes().push_forward(d_sa.T)

    # -- conversions ---------------------------------------------------------------------
    @classmethod
    def from_dense(cls, mdp: TabularMDP, *, num_successors: Optional[int] = None) -> "SparseMDP":
        """Keep the non-zero successors of each (s, a); B = the largest count (or ``num_successors``)."""
        P = np.asarray(mdp.transitions)
        nnz = int((P > 0).sum(-1).max()) if P.size else 1
        B = max(1, nnz if num_successors is None else int(num_successors))
        if B < nnz:
            raise ValueError(f"num_successors={B} is smaller than the largest successor count {nnz}")
        order = np.argsort(-P, axis=-1, kind="stable")[..., :B]
        prob = np.take_along_axis(P, order, axis=-1)
        return cls(
            successors=order.astype(np.int32),
            probabilities=prob,
            initial=mdp.initial,
            action_mask=mdp.action_mask,
            features=mdp.features,
            terminal=mdp.terminal,
        )

    def to_dense(self) -> TabularMDP:
        S, A, B = self.successors.shape
        s_idx = jnp.arange(S)[:, None, None]
        a_idx = jnp.arange(A)[None, :, None]
        P = jnp.zeros((S, A, S), self.probabilities.dtype)
        P = P.at[s_idx, a_idx, self.successors].add(self.probabilities)
        return TabularMDP(P, self.initial, features=self.features, terminal=self.terminal, action_mask=self.action_mask)

    @classmethod
    def from_edges(
        cls,
        src,
        dst,
        *,
        num_states: Optional[int] = None,
        initial=None,
        state_features=None,
        edge_features=None,
        terminal=None,
        return_edge_index: bool = False,
    ):
        """A deterministic graph MDP (B = 1) from directed edges ``src[e] -> dst[e]``.

        Action ``a`` of state ``s`` is the a-th outgoing edge of ``s`` in input order; A is the
        largest out-degree and states with fewer edges have the rest masked.

        Args:
          src, dst: int ``[E]``.
          num_states: S (default: 1 + the largest index).
          initial: ``[S]`` (default: uniform over states).
          state_features: ``[S, K1]``; edge_features: ``[E, K2]``. With edge features the MDP gets
            state-action features ``[S, A, K1 + K2]`` (state features broadcast first).
          terminal: bool ``[S]``.
          return_edge_index: also return ``edge_index`` int ``[S, A]`` (-1 where masked).
        """
        src = np.asarray(src)
        dst = np.asarray(dst)
        if src.shape != dst.shape or src.ndim != 1:
            raise ValueError(f"src and dst must be 1-D of equal length, got {src.shape} and {dst.shape}")
        if src.size == 0:
            raise ValueError("from_edges needs at least one edge")
        for name, arr in (("src", src), ("dst", dst)):
            if not np.issubdtype(arr.dtype, np.integer):
                raise ValueError(f"{name} must hold integer state indices, got dtype {arr.dtype}")
        S = int(max(src.max(), dst.max()) + 1) if num_states is None else int(num_states)
        for name, arr in (("src", src), ("dst", dst)):
            bad = (arr < 0) | (arr >= S)
            if bad.any():
                e = int(np.argmax(bad))
                raise ValueError(f"edge {e}: {name} = {arr[e]} is out of range [0, {S})")
        order = np.argsort(src, kind="stable")
        counts = np.bincount(src, minlength=S)
        A = int(counts.max())
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.empty_like(order)
        rank[order] = np.arange(src.size) - starts[src[order]]
        edge_index = np.full((S, A), -1, dtype=np.int64)
        edge_index[src, rank] = np.arange(src.size)
        mask = edge_index >= 0
        succ = np.where(mask, dst[np.maximum(edge_index, 0)], np.arange(S)[:, None])
        prob = mask.astype(np.float64)
        features = None
        if edge_features is not None:
            ef = np.asarray(edge_features, dtype=np.float64)
            if ef.ndim == 1:
                ef = ef[:, None]
            if ef.shape[0] != src.size:
                raise ValueError(f"edge_features must have one row per edge ({src.size}), got {ef.shape[0]}")
            fsa = np.where(mask[..., None], ef[np.maximum(edge_index, 0)], 0.0)
            if state_features is not None:
                sf = np.asarray(state_features, dtype=np.float64)
                fsa = np.concatenate([np.broadcast_to(sf[:, None, :], (S, A, sf.shape[1])), fsa], axis=-1)
            features = fsa
        elif state_features is not None:
            features = state_features
        if initial is None:
            initial = np.full(S, 1.0 / S)
        mdp = cls(
            succ[..., None].astype(np.int32),
            prob[..., None],
            initial,
            action_mask=mask,
            features=features,
            terminal=terminal,
        )
        return (mdp, edge_index) if return_edge_index else mdp


MDP = TabularMDP | SparseMDP
