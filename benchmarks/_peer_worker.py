"""Peer worker: times `imitation` and `irl-maxent` on one MDP (or a batch), in the peers' venv.

Run by benchmarks/peers.py as ``.venv-peers/bin/python benchmarks/_peer_worker.py IN.npz OUT.npz``.
This file imports nothing from maxent_jax (it runs under the peers' numpy 1.x / gymnasium 0.29).

Input (.npz):
  peer        "imitation" or "irl-maxent"
  horizon     T (int)
  reps        timed repetitions (median is reported by the caller)
  warmup      untimed repetitions first
  grad        1 to also time one gradient step (imitation only)
  either  successors int [N, S, A, B] + probabilities [N, S, A, B]  (dense [S, A, S] built here)
  or      transitions [N, S, A, S]
  reward      [N, S] state reward
  initial     [N, S]
  demo_counts [N, S] empirical state counts (for imitation's gradient; optional)

Output (.npz): pass_times [reps] (seconds for the whole batch), grad_times [reps] (if grad),
  visitation [N, T + 1, S] (imitation only: its `mce_occupancy_measures` D), grad [N, S]
  (imitation: the reward gradient of its MCE IRL training step), maxrss_bytes, versions.
"""

from __future__ import annotations

import importlib.metadata as md
import sys
import time
import types

import numpy as np

# stdlib + numpy only, so it imports under the peers' venv too (this script's folder is on sys.path)
from _peer_common import maxrss_bytes


def _dense(successors: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
    """`[S, A, B]` successor lists -> dense `[S, A, S]` float64 (what both peers consume)."""
    s, a, b = successors.shape
    out = np.zeros((s, a, s), dtype=np.float64)
    si = np.broadcast_to(np.arange(s)[:, None, None], (s, a, b))
    ai = np.broadcast_to(np.arange(a)[None, :, None], (s, a, b))
    np.add.at(out, (si, ai, successors), probabilities.astype(np.float64))
    return out


class StopAfter:
    """An ``eps`` for irl-maxent's ``while delta > eps`` loops that stops after exactly ``n``
    iterations, so its real loop bodies run the same number of sweeps as a horizon-T pass."""

    __array_ufunc__ = None  # make numpy scalars defer `delta > self` to `self.__lt__`

    def __init__(self, n: int):
        self.n = n
        self.count = 0

    def __lt__(self, other):  # called as `delta > eps`
        self.count += 1
        return self.count <= self.n

    def __gt__(self, other):  # `eps < delta` (not used by irl-maxent, kept symmetric)
        return self.__lt__(other)


def _env(transitions: np.ndarray, reward: np.ndarray, initial: np.ndarray, horizon: int):
    """The attributes imitation's `mce_partition_fh`/`mce_occupancy_measures` read from a
    `seals` TabularModelPOMDP (duck-typed: building a gymnasium env adds nothing timed)."""
    s, a, _ = transitions.shape
    return types.SimpleNamespace(
        horizon=horizon,
        state_dim=s,
        action_dim=a,
        n_states=s,
        n_actions=a,
        transition_matrix=transitions,
        reward_matrix=reward,
        initial_state_dist=initial,
    )


def run_imitation(job, dense_list, out):
    from imitation.algorithms import mce_irl
    import torch as th

    th.set_num_threads(max(1, th.get_num_threads()))
    horizon = int(job["horizon"])
    reward = job["reward"].astype(np.float64)
    initial = job["initial"].astype(np.float64)
    envs = [_env(p, reward[i], initial[i], horizon) for i, p in enumerate(dense_list)]

    def one_pass():
        res = []
        for env in envs:
            _, _, pi = mce_irl.mce_partition_fh(env)
            d, _ = mce_irl.mce_occupancy_measures(env, pi=pi)
            res.append(d)
        return res

    demo = job["demo_counts"].astype(np.float64) if "demo_counts" in job else np.zeros_like(reward)

    def one_grad():
        # The work of imitation's MCEIRL._train_step with a tabular reward parameter:
        # reward -> numpy, mce_occupancy_measures (its own mce_partition_fh inside),
        # loss = <visitations - demo_om, r>, loss.backward().
        grads = []
        for i, env in enumerate(envs):
            theta = th.tensor(reward[i], dtype=th.float64, requires_grad=True)
            r_np = theta.detach().cpu().numpy()
            _, visitations = mce_irl.mce_occupancy_measures(env, reward=r_np)
            weights = th.as_tensor(visitations - demo[i], dtype=th.float64)
            loss = th.dot(weights, theta)
            loss.backward()
            grads.append(theta.grad.numpy().copy())
        return grads

    d = None
    for _ in range(int(job["warmup"])):
        d = one_pass()
    pass_times, pass_cpu_times = [], []
    for _ in range(int(job["reps"])):
        t0, c0 = time.perf_counter(), time.process_time()
        d = one_pass()
        pass_times.append(time.perf_counter() - t0)
        pass_cpu_times.append(time.process_time() - c0)
    out["pass_times"] = np.array(pass_times)
    out["pass_cpu_times"] = np.array(pass_cpu_times)
    out["visitation"] = np.stack(d)
    if int(job["grad"]):
        g = one_grad()
        grad_times = []
        for _ in range(int(job["reps"])):
            t0 = time.perf_counter()
            g = one_grad()
            grad_times.append(time.perf_counter() - t0)
        out["grad_times"] = np.array(grad_times)
        out["grad"] = np.stack(g)


def run_irl_maxent(job, dense_list, out):
    # irl-maxent 0.1.0 (the PyPI release) calls `np.float` inside its causal backward loop, an
    # alias of the builtin `float` that numpy 1.24 removed; restore the alias (no other change).
    if "float" not in np.__dict__:
        np.float = float
    from irl_maxent import maxent

    horizon = int(job["horizon"])
    reward = job["reward"].astype(np.float64)
    initial = job["initial"].astype(np.float64)
    # irl-maxent's layout is p_transition[s_from, s_to, a].
    p_list = [np.ascontiguousarray(p.transpose(0, 2, 1)) for p in dense_list]
    # Its causal backward pass needs terminal states (reward_terminal = -inf elsewhere): use the
    # last state; the work per sweep does not depend on which.
    terminal = [p_list[0].shape[0] - 1]

    def one_pass():
        res = []
        for i, p in enumerate(p_list):
            stop = StopAfter(horizon)
            with np.errstate(all="ignore"):
                p_action = maxent.local_causal_action_probabilities(p, terminal, reward[i], 1.0, eps=stop)
                stop_f = StopAfter(horizon)
                d = maxent.expected_svf_from_policy(p, initial[i], terminal, p_action, eps=stop_f)
            assert stop.count == horizon + 1 and stop_f.count == horizon + 1, (
                stop.count,
                stop_f.count,
            )
            res.append(d)
        return res

    for _ in range(int(job["warmup"])):
        one_pass()
    pass_times, pass_cpu_times = [], []
    for _ in range(int(job["reps"])):
        t0, c0 = time.perf_counter(), time.process_time()
        one_pass()
        pass_times.append(time.perf_counter() - t0)
        pass_cpu_times.append(time.process_time() - c0)
    out["pass_times"] = np.array(pass_times)
    out["pass_cpu_times"] = np.array(pass_cpu_times)


def main(argv):
    inp, outp = argv[1], argv[2]
    job = dict(np.load(inp, allow_pickle=False))
    peer = str(job["peer"])
    if "transitions" in job:
        dense_list = [np.asarray(p, dtype=np.float64) for p in job["transitions"]]
    else:
        dense_list = [_dense(job["successors"][i], job["probabilities"][i]) for i in range(job["successors"].shape[0])]
    job.pop("transitions", None)
    out = {}
    if peer == "imitation":
        run_imitation(job, dense_list, out)
        out["version"] = np.array(f"imitation=={md.version('imitation')}")
    elif peer == "irl-maxent":
        run_irl_maxent(job, dense_list, out)
        out["version"] = np.array(f"irl-maxent=={md.version('irl-maxent')}")
    else:
        raise ValueError(f"unknown peer {peer!r}")
    out["maxrss_bytes"] = np.array(maxrss_bytes())
    out["numpy_version"] = np.array(np.__version__)
    np.savez(outp, **out)


if __name__ == "__main__":
    main(sys.argv)
