"""Action planes: an MDP's linear maps on ``[A, S]`` arrays, one contiguous ``[S]`` vector per
action, which the planners' ``lax.scan`` loops run on (``mdp.planes()``; see maxent_jax/mdp.py),
and the elementwise log-sum-exp helpers they share.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from maxent_jax import _validation as V
from maxent_jax._push import push_rows, take_rows

Array = jax.Array

UNROLL = 16  # short trailing axes (successors, actions) up to this size are unrolled


def max_exps_and_total(terms, *, finite_max=False):
    """For equally shaped arrays x_0..x_{n-1}: ``(m, [exp(x_i - m)], Σ_i exp(x_i - m))`` with
    m = max_i x_i held out of the gradient (``finite_max``: 0 where the max is not finite, as in
    ``jax.nn.logsumexp``).

    The reductions are n - 1 elementwise ops, not ``jnp.max`` / ``jnp.sum`` over a stacked axis:
    XLA:CPU hands those to a library kernel that took 6 ms per call at S = 100,000 (16 ns per
    element; see benchmarks/HISTORY.md)."""
    m = terms[0]
    for x in terms[1:]:
        m = jnp.maximum(m, x)
    if finite_max:
        m = jnp.where(jnp.isfinite(m), m, 0.0)
    m = jax.lax.stop_gradient(m)
    exps = [jnp.exp(x - m) for x in terms]
    total = exps[0]
    for e in exps[1:]:
        total = total + e
    return m, exps, total


def _max_and_sum_exp(terms):
    """``(m, Σ_i exp(x_i - m))`` of :func:`max_exps_and_total`, m finite."""
    m, _, total = max_exps_and_total(terms, finite_max=True)
    return m, total


def log_probabilities(p: Array) -> Array:
    """log p, NEG where p = 0 (no NaN or -inf in values or gradients for p >= 0); a NaN p
    stays NaN, as jnp's log would give it."""
    zero = p <= 0
    return jnp.where(zero, V.NEG, jnp.log(jnp.where(zero, 1.0, p)))


def logsumexp_list(terms):
    """log Σ_i exp(x_i) over a short list of equally shaped arrays, elementwise."""
    m, total = _max_and_sum_exp(terms)
    return m + jnp.log(total)


def logsumexp_planes(x: Array) -> Array:
    """``jax.nn.logsumexp(x, axis=0)`` for action planes ``[A, ...]``."""
    m = jnp.max(x, axis=0)
    m = jax.lax.stop_gradient(jnp.where(jnp.isfinite(m), m, 0.0))
    return m + jnp.log(jnp.sum(jnp.exp(x - m), axis=0))


def opaque(*arrays):
    """``arrays`` unchanged, behind an ``optimization_barrier``: XLA computes what derives from
    them at run time.

    Why: when a caller's ``jit`` closes over an MDP its arrays are constants, and XLA's constant
    folding then evaluates the masks, dead ends and log-probabilities derived from them in its
    HLO interpreter while compiling: 3.4 s for one ``reduce_or`` over the 301,790 states of the
    300k city (``benchmarks/routing_scale.py --closed``), against microseconds at run time.
    """
    return jax.lax.optimization_barrier(arrays)


class Planes:
    """An MDP's linear maps on action planes ``[A, S]`` (built by ``mdp.planes()``).

    Built once outside a ``lax.scan`` so that the re-layout of the MDP's arrays is not repeated
    per step. Attributes: ``mask`` / ``policy_mask`` bool ``[A, S]`` (valid actions; the actions a
    policy may use: all of them at action-less states, so that a softmax over them stays finite),
    ``terminal`` bool ``[S]``, ``dead_end`` bool ``[S]`` (no valid action and not terminal: a path
    cannot go on from there, so the policy there is 0 and mass that reaches it leaves the model),
    ``per_action`` (the backups run per action: ``maxent_jax.mdp.backs_up_per_action``, which the
    caller passes in).
    """

    def __init__(self, mdp, per_action: bool):
        self.num_states = mdp.num_states
        self.num_actions = mdp.num_actions
        mask, self.terminal = opaque(mdp.mask.T, mdp.terminal_mask)
        self.mask = mask
        has_action = self.mask.any(0)
        self.policy_mask = jnp.where(has_action[None], self.mask, True)
        self.dead_end = ~has_action & ~self.terminal
        self.per_action = per_action

    def expected_next(self, v: Array) -> Array:  # [S] -> [A, S]
        raise NotImplementedError

    def log_expected_next(self, log_z: Array) -> Array:  # [S] -> [A, S]
        raise NotImplementedError

    def push_forward(self, d_as: Array) -> Array:  # [A, S] -> [S]
        raise NotImplementedError

    # The soft backup's view of the maps. ``per_action`` (large MDPs): one array per action
    # instead of stacked planes; XLA:CPU then fuses a whole backup step into one loop over states
    # (the stacked [A, S] form made it materialise the planes and recompute the max over actions
    # in the reverse pass, and the reward's cotangent became pads of a stacked plane;
    # benchmarks/HISTORY.md). Small MDPs keep the planes: a smaller program to compile.

    def continuation_offsets(self, method: str):
        """The part of each action's continuation that does not depend on the values (A arrays
        ``[S]``, folded into the reward once, outside a backward scan), or None."""
        del method
        return None

    def continuation_planes(self, v: Array, method: str) -> Array:
        """The continuation of a backup from ``v`` (``causal``: E[v(s')]; ``ziebart2008``:
        log E[exp v(s')]) minus :meth:`continuation_offsets`, as planes ``[A, S]``."""
        return self.expected_next(v) if method == "causal" else self.log_expected_next(v)

    def continuations(self, v: Array, method: str) -> list:
        """:meth:`continuation_planes` as A arrays, one per action."""
        x = self.continuation_planes(v, method)
        return [x[a] for a in range(self.num_actions)]

    def continuation_at(self, v: Array, s: Array, a: Array, method: str) -> Array:
        """:meth:`continuations` of action ``a[n]`` at state ``s[n]`` only (int ``[N]``): ``[N]``
        (``[N, M]`` for batch values ``[S, M]``; per-column ``s``, ``a`` ``[N, M]``: column m
        at ``s[:, m]``)."""
        x = self.continuation_planes(v, method)
        if s.ndim == 2 and jnp.ndim(v) == 2:
            return x[a, s, jnp.arange(v.shape[-1])]
        return x[a, s]


class DensePlanes(Planes):
    def __init__(self, mdp, per_action: bool, forward_copy: bool = False):
        super().__init__(mdp, per_action)
        (self.transitions,) = opaque(mdp.transitions)
        # push_forward is a vector-matrix product on P, which XLA:CPU runs at ~60 % of the
        # matrix-vector speed of expected_next; with forward_copy it becomes a matrix-vector
        # product on a transposed copy [S', A·S] made once (twice the memory while it lives).
        S = mdp.num_states
        self.transposed = jnp.transpose(mdp.transitions, (2, 1, 0)).reshape(S, -1) if forward_copy else None

    def expected_next(self, v):
        return (self.transitions @ v).T

    def log_expected_next(self, log_z):
        return jax.nn.logsumexp(log_probabilities(self.transitions) + log_z, axis=-1).T

    def continuation_at(self, v, s, a, method):
        P = self.transitions[s, a]  # [N, S]
        if method == "causal":
            return P @ v
        return jax.nn.logsumexp(log_probabilities(P) + v, axis=-1)

    def push_forward(self, d_as):
        if self.transposed is not None:
            return self.transposed @ d_as.reshape(-1)
        # A vector-matrix product over the contiguous [S·A, S] view: the einsum form made XLA:CPU
        # copy P into an [A, S, S] layout on every step (see benchmarks/HISTORY.md).
        S = self.num_states
        return jnp.dot(d_as.T.reshape(-1), self.transitions.reshape(-1, S))


class SparsePlanes(Planes):
    # The successor axis B is small (1-8): one gather / scatter per (successor slot, action) on a
    # contiguous [S] vector, combined with elementwise ops; larger B falls back to reductions.
    def __init__(self, mdp, per_action: bool):
        super().__init__(mdp, per_action)
        succ, prob = opaque(mdp.successors, mdp.probabilities)
        self.successors = jnp.transpose(succ, (2, 1, 0))  # [B, A, S]
        self.probabilities = jnp.transpose(prob, (2, 1, 0))

    def expected_next(self, v):
        succ, prob = self.successors, self.probabilities
        if succ.shape[0] > UNROLL:
            return jnp.sum(self._column(prob) * self._take(v, succ), axis=0)
        return self.continuation_planes(v, "causal")

    def log_expected_next(self, log_z):
        succ, p = self.successors, self.probabilities
        if succ.shape[0] > UNROLL:
            return logsumexp_planes(self._column(log_probabilities(p)) + self._take(log_z, succ))
        x = self.continuation_planes(log_z, "ziebart2008")
        offsets = self.continuation_offsets("ziebart2008")
        return x if offsets is None else x + jnp.stack(offsets)

    def push_forward(self, d_as):
        # A primitive with its own batching rule (maxent_jax/_push.py): under jax.vmap, JAX's
        # scatter rule would scatter M·N scalar updates one at a time (12x slower than a loop).
        return push_rows(d_as, self.probabilities, self.successors)

    # Per-action continuations (see Planes), which the maps above are built from. With one
    # successor per action the log-space continuation is log P + v(s'): log P is an offset,
    # added to the reward once.
    _take = staticmethod(take_rows)

    def _column(self, x: Array) -> Array:
        """A per-state array ``[S]`` (or ``[N]``) shaped to broadcast against the values."""
        return x

    def continuation_offsets(self, method):
        if method == "causal" or self.successors.shape[0] != 1:
            return None
        log_p = log_probabilities(self.probabilities[0])
        return [self._column(log_p[a]) for a in range(self.num_actions)]

    def _continuation(self, v, succ, p, method, take, column=None):
        # one action's successor slots: succ, p [B, N] (N = S in a backup, the demonstrated
        # states in continuation_at); column: how p broadcasts against take's values
        column = column or self._column
        if method == "causal":
            x = column(p[0]) * take(v, succ[0])
            for b in range(1, succ.shape[0]):
                x = x + column(p[b]) * take(v, succ[b])
            return x
        if succ.shape[0] == 1:
            return take(v, succ[0])  # log P is in continuation_offsets
        log_p = log_probabilities(p)
        return logsumexp_list([column(log_p[b]) + take(v, succ[b]) for b in range(succ.shape[0])])

    def continuations(self, v, method):
        if self.successors.shape[0] > UNROLL:
            return super().continuations(v, method)
        return [
            self._continuation(v, self.successors[:, a], self.probabilities[:, a], method, self._take)
            for a in range(self.num_actions)
        ]

    def continuation_planes(self, v, method):
        if self.successors.shape[0] > UNROLL:
            return super().continuation_planes(v, method)
        return jnp.stack(self.continuations(v, method))

    def continuation_at(self, v, s, a, method):
        if self.successors.shape[0] > UNROLL:
            return super().continuation_at(v, s, a, method)
        return self._continuation(v, self.successors[:, a, s], self.probabilities[:, a, s], method, lambda v, i: v[i])
