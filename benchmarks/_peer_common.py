"""Shared pieces of the benchmarks: NumPy MDP generators, NumPy references, timing, bandwidth.

Everything here is plain NumPy except the ``jax_*`` helpers, which import jax and maxent_jax
lazily (so the generators can be imported anywhere).
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

# --------------------------------------------------------------------------------------------
# MDP generators (plain NumPy, deterministic in their seed)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NumpyMDP:
    """One MDP as NumPy arrays: sparse (`successors`/`probabilities` `[S, A, B]`) or dense
    (`transitions` `[S, A, S]`), with a state reward `[S]` and start distribution `[S]`."""

    name: str
    reward: np.ndarray
    initial: np.ndarray
    successors: np.ndarray | None = None
    probabilities: np.ndarray | None = None
    transitions: np.ndarray | None = None

    @property
    def num_states(self) -> int:
        return self.reward.shape[0]

    @property
    def num_actions(self) -> int:
        x = self.successors if self.successors is not None else self.transitions
        return x.shape[1]

    @property
    def sparse(self) -> bool:
        return self.successors is not None

    def dense_bytes(self, itemsize: int = 8) -> int:
        s, a = self.num_states, self.num_actions
        return s * a * s * itemsize


def _reward_initial(rng: np.random.Generator, s: int):
    reward = rng.normal(0.0, 1.0, size=s)
    initial = rng.random(s) + 0.1
    return reward, initial / initial.sum()


def random_sparse(num_states: int, num_actions: int = 4, num_successors: int = 4, *, seed=0):
    """Random stochastic MDP: each (s, a) has `num_successors` uniformly drawn successors with
    Dirichlet(1) probabilities. `successors` int32 `[S, A, B]`, `probabilities` f64 `[S, A, B]`."""
    rng = np.random.default_rng(seed)
    s, a, b = num_states, num_actions, num_successors
    succ = rng.integers(0, s, size=(s, a, b), dtype=np.int64).astype(np.int32)
    prob = rng.dirichlet(np.ones(b), size=(s, a))
    reward, initial = _reward_initial(rng, s)
    return NumpyMDP(f"sparse-random B={b}", reward, initial, successors=succ, probabilities=prob)


def gridworld(width: int, *, slip: float = 0.1, seed=0):
    """`width` x `width` gridworld, 4 actions (right, left, down, up); the intended move happens
    with probability 1 - slip, each other move with slip / 3; moves off the grid stay put.
    Sparse form with B = 4 (the four outcomes)."""
    rng = np.random.default_rng(seed)
    s = width * width
    ys, xs = np.divmod(np.arange(s), width)
    moves = [(0, 1), (0, -1), (1, 0), (-1, 0)]
    dest = np.empty((s, 4), dtype=np.int32)
    for m, (dy, dx) in enumerate(moves):
        ny = np.clip(ys + dy, 0, width - 1)
        nx = np.clip(xs + dx, 0, width - 1)
        dest[:, m] = ny * width + nx
    succ = np.broadcast_to(dest[:, None, :], (s, 4, 4)).astype(np.int32).copy()
    prob = np.full((4, 4), slip / 3.0)
    np.fill_diagonal(prob, 1.0 - slip)
    prob = np.broadcast_to(prob[None], (s, 4, 4)).copy()
    reward, initial = _reward_initial(rng, s)
    return NumpyMDP(f"gridworld {width}x{width}", reward, initial, successors=succ, probabilities=prob)


def dense_random(num_states: int, num_actions: int = 4, *, seed=0):
    """Fully dense random MDP: P(.|s, a) = normalised uniform(0, 1) over all S states."""
    rng = np.random.default_rng(seed)
    s, a = num_states, num_actions
    p = rng.random((s, a, s))
    p /= p.sum(axis=-1, keepdims=True)
    reward, initial = _reward_initial(rng, s)
    return NumpyMDP("dense-random", reward, initial, transitions=p)


def make_mdp(kind: str, size: int, *, seed=0, num_actions: int = 4) -> NumpyMDP:
    if kind == "sparse":
        return random_sparse(size, num_actions, 4, seed=seed)
    if kind == "grid":
        return gridworld(size, seed=seed)
    if kind == "dense":
        return dense_random(size, num_actions, seed=seed)
    raise ValueError(f"make_mdp: unknown kind {kind!r} (expected 'sparse', 'grid' or 'dense')")


def make_batch(kind: str, size: int, *, batch: int = 0, seed=0, num_actions: int = 4) -> list[NumpyMDP]:
    """The MDPs of one case: seeds seed..seed+batch-1 (one MDP when batch is 0)."""
    return [make_mdp(kind, size, seed=seed + i, num_actions=num_actions) for i in range(batch or 1)]


def to_dense(m: NumpyMDP) -> np.ndarray:
    """Dense `[S, A, S]` float64 transitions of a NumpyMDP."""
    if m.transitions is not None:
        return m.transitions
    s, a, b = m.successors.shape
    out = np.zeros((s, a, s))
    si = np.broadcast_to(np.arange(s)[:, None, None], (s, a, b))
    ai = np.broadcast_to(np.arange(a)[None, :, None], (s, a, b))
    np.add.at(out, (si, ai, m.successors), m.probabilities)
    return out


def sample_demos(m: NumpyMDP, horizon: int, num: int = 32, *, seed=1):
    """`num` trajectories of `horizon` actions under the uniform policy: states int32
    `[num, horizon + 1]`, actions int32 `[num, horizon]` (all valid under the dynamics)."""
    rng = np.random.default_rng(seed)
    s_n, a_n = m.num_states, m.num_actions
    states = np.empty((num, horizon + 1), dtype=np.int32)
    actions = rng.integers(0, a_n, size=(num, horizon)).astype(np.int32)
    states[:, 0] = rng.choice(s_n, size=num, p=m.initial)
    for t in range(horizon):
        s, a = states[:, t], actions[:, t]
        if m.sparse:
            p = m.probabilities[s, a]  # [num, B]
            k = (rng.random((num, 1)) > np.cumsum(p, axis=1)).sum(axis=1)
            k = np.minimum(k, p.shape[1] - 1)
            states[:, t + 1] = m.successors[s, a, k]
        else:
            p = m.transitions[s, a]  # [num, S]
            k = (rng.random((num, 1)) > np.cumsum(p, axis=1)).sum(axis=1)
            states[:, t + 1] = np.minimum(k, s_n - 1)
    return states, actions


# --------------------------------------------------------------------------------------------
# NumPy reference of imitation's finite-horizon MCE recurrences on the sparse form
# (written from Ziebart 2010 eqs. 9.1-9.3 and imitation's documented conventions: V_T = 0,
# Q_t = r(s) + sum_s' P V_{t+1}, V_t = logsumexp_a Q_t, D_0 = initial, D_{t+1} = sum P pi D_t)
# --------------------------------------------------------------------------------------------


def numpy_mce_sparse(m: NumpyMDP, horizon: int):
    """Returns (policy `[T, S, A]`, visitation `[T + 1, S]`) in float64 for a sparse NumpyMDP."""
    succ, prob, r = m.successors, m.probabilities, m.reward
    s_n, a_n, _ = succ.shape
    v_next = np.zeros(s_n)
    policy = np.empty((horizon, s_n, a_n))
    for t in reversed(range(horizon)):
        q = r[:, None] + (prob * v_next[succ]).sum(-1)
        qmax = q.max(axis=1, keepdims=True)
        v = (qmax + np.log(np.exp(q - qmax).sum(axis=1, keepdims=True)))[:, 0]
        policy[t] = np.exp(q - v[:, None])
        v_next = v
    d = np.empty((horizon + 1, s_n))
    d[0] = m.initial
    for t in range(horizon):
        w = (d[t][:, None] * policy[t])[:, :, None] * prob
        d[t + 1] = np.bincount(succ.ravel(), weights=w.ravel(), minlength=s_n)
    return policy, d


def numpy_mce_dense(m: NumpyMDP, horizon: int):
    """(policy `[T, S, A]`, visitation `[T + 1, S]`) in float64 for a dense NumpyMDP (same
    recurrences as `numpy_mce_sparse`)."""
    P, r = m.transitions, m.reward
    v_next = np.zeros(P.shape[0])
    policy = np.empty((horizon,) + P.shape[:2])
    for t in reversed(range(horizon)):
        q = r[:, None] + P @ v_next
        qmax = q.max(axis=1, keepdims=True)
        v = (qmax + np.log(np.exp(q - qmax).sum(axis=1, keepdims=True)))[:, 0]
        policy[t] = np.exp(q - v[:, None])
        v_next = v
    d = np.empty((horizon + 1, P.shape[0]))
    d[0] = m.initial
    for t in range(horizon):
        d[t + 1] = (d[t][:, None] * policy[t]).reshape(-1) @ P.reshape(-1, P.shape[0])
    return policy, d


def numpy_mce(m: NumpyMDP, horizon: int):
    """`numpy_mce_sparse` or `numpy_mce_dense`, by the MDP's form."""
    return numpy_mce_sparse(m, horizon) if m.sparse else numpy_mce_dense(m, horizon)


# --------------------------------------------------------------------------------------------
# Machine limits and timing
# --------------------------------------------------------------------------------------------


def memcpy_bandwidth(nbytes: int = 256 * 2**20, reps: int = 7) -> float:
    """Best-of-`reps` NumPy copy bandwidth in bytes/s, counting read + write (2 x nbytes per
    copy) — the rate at which a streaming kernel can touch memory on this machine."""
    src = np.ones(nbytes // 8)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best


def pass_bytes(m: NumpyMDP, horizon: int, itemsize: int) -> int:
    """Lower bound on the bytes one backward + forward pass must read: the transition model once
    per step in each direction (dense: S*A*S values; sparse: S*A*B successor ids (int32) and
    probabilities, plus the gathered/scattered value per entry)."""
    s, a = m.num_states, m.num_actions
    if m.sparse:
        b = m.successors.shape[2]
        per_dir = s * a * b * (4 + 2 * itemsize)
    else:
        per_dir = s * a * s * itemsize
    return 2 * horizon * per_dir


def maxrss_bytes() -> int:
    """Peak resident set size of this process (VmHWM; unlike ru_maxrss it does not carry the
    parent's peak across fork + exec)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def median(xs) -> float:
    return float(statistics.median(xs))


def fmt_time(x) -> str:
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    if x < 1e-3:
        return f"{x * 1e6:.0f} us"
    if x < 1:
        return f"{x * 1e3:.2f} ms"
    return f"{x:.2f} s"


def fmt_bytes(x) -> str:
    if x is None:
        return "-"
    return f"{x / 2**30:.2f} GiB" if x >= 2**30 else f"{x / 2**20:.0f} MiB"


def print_table(rows: list[dict], columns: list[tuple[str, str]]):
    """Print rows as a Markdown table; `columns` is [(key, header)]."""
    cells = [[str(r.get(k, "")) for k, _ in columns] for r in rows]
    heads = [h for _, h in columns]
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(heads)]
    line = lambda xs: "| " + " | ".join(x.ljust(w) for x, w in zip(xs, widths)) + " |"  # noqa: E731
    print(line(heads))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for c in cells:
        print(line(c))


# --------------------------------------------------------------------------------------------
# JAX side (lazy imports)
# --------------------------------------------------------------------------------------------


def jax_mdp(m: NumpyMDP, dtype):
    """maxent_jax MDP (SparseMDP or TabularMDP) of a NumpyMDP, in `dtype`."""
    import jax.numpy as jnp
    import maxent_jax as mx

    init = jnp.asarray(m.initial, dtype)
    if m.sparse:
        return mx.SparseMDP(
            successors=jnp.asarray(m.successors, jnp.int32),
            probabilities=jnp.asarray(m.probabilities, dtype),
            initial=init,
        )
    return mx.TabularMDP(transitions=jnp.asarray(m.transitions, dtype), initial=init)


def jax_functions(horizon: int):
    """(pass_fn, grad_fn), unjitted: pass = soft_value_iteration + state_visitation;
    grad = jax.grad of log_likelihood with respect to the state reward."""
    import jax
    import maxent_jax as mx

    def pass_fn(mdp, reward):
        sv = mx.soft_value_iteration(mdp, reward, horizon=horizon)
        return mx.state_visitation(mdp, sv.policy)

    def grad_fn(mdp, reward, demos):
        return jax.grad(lambda r: mx.log_likelihood(mdp, r, demos, horizon=horizon))(reward)

    return pass_fn, grad_fn


class JaxCase(NamedTuple):
    """The maxent_jax side of one benchmark case: the NumPy MDPs it came from, the (vmapped when
    batched) pass and gradient functions, and their arguments."""

    mdps_np: list
    pass_fn: Callable
    grad_fn: Callable
    mdp: Any
    reward: Any
    demos: Any


def jax_case(
    kind: str, size: int, *, horizon: int, dtype, batch: int = 0, seed: int = 0, num_actions: int = 4
) -> JaxCase:
    """Build a case: `batch` MDPs (seeds seed..seed+batch-1) stacked for jax.vmap, or one MDP;
    32 demonstrations per MDP; reward and MDP in `dtype`."""
    import jax
    import jax.numpy as jnp
    import maxent_jax as mx

    ms = make_batch(kind, size, batch=batch, seed=seed, num_actions=num_actions)
    mdps = [jax_mdp(m, dtype) for m in ms]
    rewards = [jnp.asarray(m.reward, dtype) for m in ms]
    demos = []
    for i, m in enumerate(ms):
        s, a = sample_demos(m, horizon, 32, seed=100 + i)
        demos.append(mx.Demonstrations(jnp.asarray(s), jnp.asarray(a)))
    pass_fn, grad_fn = jax_functions(horizon)
    if not batch:
        return JaxCase(ms, pass_fn, grad_fn, mdps[0], rewards[0], demos[0])
    stack = lambda xs: jax.tree_util.tree_map(lambda *l: jnp.stack(l), *xs)  # noqa: E731
    return JaxCase(ms, jax.vmap(pass_fn), jax.vmap(grad_fn), stack(mdps), stack(rewards), stack(demos))


def compile_fn(fn, args):
    """jit + lower + compile `fn` for `args`; returns (compiled, seconds)."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_calls(compiled, args, *, reps: int, warmup: int = 1, min_seconds: float = 0.0, max_reps: int = 101):
    """`warmup` untimed calls, then the median wall time of `reps` calls (each blocked until
    ready), or of as many more as fill `min_seconds` (at most `max_reps`; the warm-up is then as
    long as a quarter of that, too). Returns (median_s, min_s, out).

    Why `min_seconds`: calls of a few milliseconds on a shared 2-core machine vary by 2x from
    one to the next, and the first ones after compiling are the slowest (the median of five after
    one warm-up was 9.7 ms where the same pass ran 5-6 ms from the tenth call on)."""
    import jax

    out = None
    t_start = time.perf_counter()
    n = 0
    while n < warmup or (time.perf_counter() - t_start < min_seconds / 4 and n < max_reps):
        out = jax.block_until_ready(compiled(*args))
        n += 1
    times = []
    t_start = time.perf_counter()
    while len(times) < reps or (time.perf_counter() - t_start < min_seconds and len(times) < max_reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return median(times), min(times), out


def cpu_per_call(compiled, args, *, seconds: float = 0.5, max_calls: int = 101) -> float:
    """The process's CPU time (every thread's, XLA's pool included) per call of `compiled`, over
    as many calls as fill `seconds` (at least 3, at most `max_calls`), after one warm-up call."""
    import jax

    jax.block_until_ready(compiled(*args))
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while n < 3 or (time.perf_counter() - t0 < seconds and n < max_calls):
        jax.block_until_ready(compiled(*args))
        n += 1
    return (time.process_time() - c0) / n


def ns_per_exp(dtype, reps: int = 20) -> float:
    """One exp's cost in this process, in ns: eight exps fused per element of a 2^22-element array
    of `dtype`, so that memory traffic and the call's fixed overhead do not count (median of
    `reps` calls)."""
    import jax
    import jax.numpy as jnp

    x = jnp.asarray(np.random.default_rng(0).normal(size=2**22), dtype)
    exps = jax.jit(lambda x: sum(jnp.exp(x * (1.0 + 0.01 * i)) for i in range(8)))
    med, _, _ = time_calls(exps, (x,), reps=reps, warmup=2)
    return med / (8 * x.size) * 1e9


def pass_transcendentals(ms: list, horizon: int) -> int:
    """The exps and logs one backward + forward pass cannot do without: per step, the backward
    step's softmax takes one exp per (state, action) and one log per state; the forward step
    (a product with the policy) none."""
    return horizon * sum(m.num_states * (m.num_actions + 1) for m in ms)


def time_compiled(fn, args, *, reps: int, warmup: int = 1):
    """compile (timed apart) + `time_calls`. Returns (compile_s, median_s, out)."""
    compiled, compile_s = compile_fn(fn, args)
    med, _, out = time_calls(compiled, args, reps=reps, warmup=warmup)
    return compile_s, med, out


def load_note() -> str:
    try:
        la = os.getloadavg()
        return f"load average {la[0]:.1f} on {os.cpu_count()} CPUs"
    except OSError:
        return f"{os.cpu_count()} CPUs"


def dump_json(obj, path=None):
    s = json.dumps(obj, default=lambda x: x.item() if hasattr(x, "item") else str(x))
    if path is None:
        print(s, flush=True)
    else:
        with open(path, "w") as f:
            f.write(s)


def env_threads_note() -> str:
    return f"{os.cpu_count()} CPUs"


def timed_call(f):
    """``(f(), wall seconds, CPU seconds of this process)``, the result blocked on (jax's
    ``block_until_ready``)."""
    import jax

    t, c = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(f())
    return out, time.perf_counter() - t, time.process_time() - c
