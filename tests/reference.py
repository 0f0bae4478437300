"""Independent plain-NumPy references: Python loops, probability space where possible, float64.

Written from the equations in docs/api.md, not from the package: they share no code with it.
"""

from __future__ import annotations

import math

import numpy as np


def _valid(mask, s, a):
    return mask is None or bool(mask[s, a])


def soft_values(P, r_sa, T, *, method="causal", discount=1.0, mask=None, terminal=None, boundary="fixed"):
    """Returns (Q [T,S,A], V [T+1,S], policy [T,S,A]) by explicit loops.

    causal: Q = r + γ Σ P V', V = log Σ_a exp Q.  ziebart2008 in probability space:
    Z_{s,a} = exp(r) (Σ_s' P Z'(s'))^γ, Z_s = Σ_a Z_{s,a}; Q = log Z_{s,a}, V = log Z_s.
    Terminal states: V = 0 (Z = 1), no decisions. Goal boundary: Z_T = 1 at terminal states, 0 elsewhere.
    """
    S, A, _ = P.shape
    term = np.zeros(S, bool) if terminal is None else np.asarray(terminal)
    V = np.zeros((T + 1, S))
    if boundary == "goal":
        V[T] = np.where(term, 0.0, -np.inf)
    Q = np.full((T, S, A), -np.inf)
    pi = np.zeros((T, S, A))
    for t in reversed(range(T)):
        for s in range(S):
            if term[s]:
                V[t, s] = 0.0
                valid = [a for a in range(A) if _valid(mask, s, a)] or list(range(A))
                for a in valid:
                    pi[t, s, a] = 1.0 / len(valid)
                continue
            z_s = 0.0
            for a in range(A):
                if not _valid(mask, s, a):
                    continue
                if method == "causal":
                    ev = sum(P[s, a, n] * V[t + 1, n] for n in range(S) if P[s, a, n] > 0)
                    Q[t, s, a] = r_sa[s, a] + discount * ev
                else:
                    z_next = sum(P[s, a, n] * math.exp(V[t + 1, n]) for n in range(S) if P[s, a, n] > 0)
                    Q[t, s, a] = r_sa[s, a] + discount * (math.log(z_next) if z_next > 0 else -np.inf)
                z_s += math.exp(Q[t, s, a])
            V[t, s] = math.log(z_s) if z_s > 0 else -np.inf
            for a in range(A):
                if _valid(mask, s, a) and z_s > 0:
                    pi[t, s, a] = math.exp(Q[t, s, a]) / z_s
    return Q, V, pi


def visitation(P, pi, d0, terminal=None):
    """D [T+1, S] and D_sa [T, S, A] by loops; terminal states absorb and make no decisions."""
    T, S, A = pi.shape
    term = np.zeros(S, bool) if terminal is None else np.asarray(terminal)
    D = np.zeros((T + 1, S))
    Dsa = np.zeros((T, S, A))
    D[0] = d0
    for t in range(T):
        for s in range(S):
            if term[s]:
                D[t + 1, s] += D[t, s]
                continue
            for a in range(A):
                Dsa[t, s, a] = D[t, s] * pi[t, s, a]
                for n in range(S):
                    D[t + 1, n] += Dsa[t, s, a] * P[s, a, n]
    return D, Dsa


def stationary_soft_values(P, r_sa, discount, iterations=5000, mask=None):
    """Infinite-horizon causal soft values by plain iteration."""
    S, A, _ = P.shape
    V = np.zeros(S)
    for _ in range(iterations):
        Q = r_sa + discount * np.einsum("san,n->sa", P, V)
        if mask is not None:
            Q = np.where(mask, Q, -np.inf)
        m = Q.max(1)
        V = m + np.log(np.exp(Q - m[:, None]).sum(1))
    pi = np.exp(Q - V[:, None])
    return V, pi


def enumerate_paths(P, r_sa, d0, T, *, mask=None, terminal=None, boundary="fixed"):
    """Every path of a DETERMINISTIC MDP with its probability P(ζ) = μ(s0) exp(R(ζ)) / Z(s0).

    A path stops at a terminal state; with boundary="goal" only paths that end in one count.
    Returns a list of (states, actions, probability, log P(ζ | s0)).
    """
    S, A, _ = P.shape
    term = np.zeros(S, bool) if terminal is None else np.asarray(terminal)
    nxt = P.argmax(-1)
    paths = []

    def extend(states, actions, ret):
        s = states[-1]
        if term[s] or len(actions) == T:
            if boundary == "goal" and not term[s]:
                return
            paths.append((tuple(states), tuple(actions), ret))
            return
        for a in range(A):
            if _valid(mask, s, a):
                extend(states + [int(nxt[s, a])], actions + [a], ret + r_sa[s, a])

    for s0 in range(S):
        if d0[s0] > 0:
            extend([s0], [], 0.0)
    log_z = {}
    for states, _, ret in paths:
        log_z.setdefault(states[0], []).append(ret)
    log_z = {s: np.logaddexp.reduce(v) for s, v in log_z.items()}
    out = []
    for states, actions, ret in paths:
        lp = ret - log_z[states[0]]
        out.append((states, actions, d0[states[0]] * math.exp(lp), lp))
    return out


def soft_policy_values(P, r_sa, discount, pi, terminal=None):
    """V of the stationary policy ``pi`` in the soft (entropy-regularised) MDP, by a dense linear
    solve: V = Σ_a π (r - log π) + γ P_π V, V = 0 at terminal states. At the soft-optimal policy
    this is V* (and V* is stationary in π, so a policy off by ε gives V off by O(ε²))."""
    S = P.shape[0]
    live = np.ones(S, bool) if terminal is None else ~np.asarray(terminal)
    P_pi = np.einsum("sa,san->sn", pi, P) * live[:, None]
    log_pi = np.log(np.where(pi > 0, pi, 1.0))
    b = np.sum(np.where(pi > 0, pi * (r_sa - log_pi), 0.0), axis=1) * live
    return np.linalg.solve(np.eye(S) - discount * P_pi, b)


def discounted_occupancy(P, pi, d0, discount):
    """d = d0 + γ P_πᵀ d by a dense linear solve (no terminal states)."""
    P_pi = np.einsum("sa,san->sn", pi, P)
    return np.linalg.solve(np.eye(P.shape[0]) - discount * P_pi.T, d0)


# imitation 1.0.1's MCE IRL quantities (imitation.algorithms.mce_irl), written from its documented
# definitions; imitation is not a dependency. Its reward is a function of the state.


def imitation_partition(P, r_s, T, discount):
    """``mce_partition_fh``: V [T, S], Q [T, S, A], π [T, S, A]; Q[T-1] = r (nothing after T)."""
    S, A, _ = P.shape
    V = np.zeros((T, S))
    Q = np.zeros((T, S, A))
    for t in reversed(range(T)):
        nxt = np.zeros(S) if t == T - 1 else V[t + 1]
        Q[t] = r_s[:, None] + discount * (P @ nxt)
        m = Q[t].max(1)
        V[t] = m + np.log(np.exp(Q[t] - m[:, None]).sum(1))
    return V, Q, np.exp(Q - V[:, :, None])


def imitation_occupancy(P, initial, pi, discount):
    """``mce_occupancy_measures``: D [T + 1, S] and Dcum = Σ_{t=0}^{T} γ^t D[t] (T + 1 rows)."""
    T, S, A = pi.shape
    D = np.zeros((T + 1, S))
    D[0] = initial
    for t in range(T):
        for a in range(A):
            D[t + 1] += (D[t] * pi[t, :, a]) @ P[:, a, :]
    return D, (discount ** np.arange(T + 1)) @ D


def imitation_demo_occupancy(trajectories, S, discount):
    """``MCEIRL._set_demo_from_trajectories``: Σ over each trajectory's observations of γ^t,
    averaged over trajectories."""
    om = np.zeros(S)
    for obs in trajectories:
        w = 1.0
        for s in obs:
            om[s] += w
            w *= discount
    return om / len(trajectories)


def state_occupancy_dual(P, initial, r_s, T, discount, om, terminal=None):
    """The MCE dual of a state occupancy in imitation's T + 1-row convention, written out:
    log-partition of the path reward Σ_{t=0}^{T} γ^t r(s_t) (W_T = r; W_t = r + log Σ_a
    exp(γ P W_{t+1}); an absorbed terminal state keeps collecting r) minus <om, r>."""
    S = P.shape[0]
    term = np.zeros(S, bool) if terminal is None else np.asarray(terminal)
    W = r_s.copy()
    for _ in range(T):
        c = discount * (P @ W)
        m = c.max(1)
        W = np.where(term, r_s + discount * W, r_s + m + np.log(np.exp(c - m[:, None]).sum(1)))
    return initial @ W - om @ r_s
