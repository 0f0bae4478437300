"""Benchmark: ``jax.vmap`` against a loop of single jitted calls, for the two kinds of batch.

    python3 benchmarks/batched.py [--quick | --full] [--only sweep|mdps] [--crossover]
    PYTHONPATH=<other checkout> python3 benchmarks/batched.py ...   # A/B another version

* **sweep**: one sparse MDP (A = 4, B = 4, T = 50, float32), M rewards: the batch a
  hyperparameter sweep makes (maxent_jax takes its batch-innermost fast path).
* **mdps**: M different sparse MDPs of one shape, stacked (maxent_jax runs the plain kernels once
  on their block-diagonal MDP of M·S states).

For each case: **pass** = ``soft_value_iteration`` + ``state_visitation``; **grad** =
``jax.vmap(jax.grad(log_likelihood))`` w.r.t. the state reward (32 demonstrations per MDP). The
loop is a Python loop of one jitted single call per batch element (what a user writes without
vmap); the vmap is ``jax.jit(jax.vmap(...))``. Times are medians after a warm-up call, each
``block_until_ready``, in wall time and in this process's CPU time (all threads: the steadier
figure on a shared machine); compile time (``lower().compile()``) apart. Agreement = max |vmap - loop|
of the visitation (pass) or the gradient (grad). ``exp frac`` = (the pass's one exp per (t, s,
a, batch element) at this machine's measured exp throughput) / the vmap time: the fraction of the
exp-bound limit reached. ``mem`` = the compiled vmap program's argument + output + temporary
bytes (``memory_analysis``); the process's peak RSS is printed at the end. ``--crossover`` times
the stacked-MDP pass under ``jax.vmap`` against a ``lax.map`` of the whole pass and the loop.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

# maxent_jax comes from PYTHONPATH (or the installed package), so that another checkout can be
# timed with the same script: PYTHONPATH=<checkout> python3 benchmarks/batched.py.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import _peer_common as pc  # noqa: E402
import maxent_jax as mj  # noqa: E402

A, B, T = 4, 4, 50
PROFILES = {
    # (case, S, M)
    "quick": [("sweep", 256, 16), ("sweep", 4096, 64), ("mdps", 256, 64)],
    "default": [("sweep", 256, 64), ("sweep", 1024, 64), ("sweep", 4096, 16), ("sweep", 4096, 64),
                ("sweep", 4096, 256), ("sweep", 16384, 64), ("mdps", 256, 16), ("mdps", 256, 64),
                ("mdps", 256, 256), ("mdps", 1024, 64), ("mdps", 4096, 16)],
    "full": [(c, s, m) for c in ("sweep", "mdps") for s in (256, 1024, 4096, 16384) for m in (16, 64, 256)],
    # benchmarks/gpu.py runs these (sparse S up to 10^6, batches up to 4096; float32 policies of
    # M * T * S * A * 4 bytes: 6.4 GiB at S = 10^6, M = 8).
    "gpu": [("sweep", 1024, 4096), ("sweep", 16384, 256), ("sweep", 100_000, 64), ("sweep", 1_000_000, 8),
            ("mdps", 256, 1024), ("mdps", 256, 4096)],
    "gpu-smoke": [("sweep", 256, 32), ("mdps", 64, 16)],
}
TARGETS = {("sweep", 4096, 64): 1.5, ("mdps", 256, 256): 1.0}


def exp_ns(dtype) -> float:
    """Nanoseconds per float exp on this machine (XLA:CPU, 2^22 elements, best of 9)."""
    x = jnp.linspace(-3.0, 3.0, 1 << 22, dtype=dtype)
    f = jax.jit(jnp.exp)
    jax.block_until_ready(f(x))
    best = min(_timed(f, x) for _ in range(9))
    return best / x.size * 1e9


def _timed(f, *args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - t0


def _wall_cpu(f, *args):
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - t0, time.process_time() - c0


def median_time(f, args, reps) -> float:
    """Median wall time of ``reps`` calls after a warm-up call."""
    return median_times(f, args, reps)[0]


def median_times(f, args, reps):
    """(median wall, median CPU time of this process, all threads) of ``reps`` calls after a
    warm-up call. On a shared machine the CPU time is the steadier figure."""
    jax.block_until_ready(f(*args))
    w, c = zip(*[_wall_cpu(f, *args) for _ in range(reps)])
    return float(np.median(w)), float(np.median(c))


def build(case, S, M, dtype, seed=0):
    """(mdp (shared or stacked), rewards [M, S], demos (shared or stacked), list of per-element
    (mdp, reward, demos))."""
    ms = pc.make_batch("sparse", S, batch=M if case == "mdps" else 1, seed=seed, num_actions=A)
    mdps = [pc.jax_mdp(m, dtype) for m in ms]
    rng = np.random.default_rng(seed + 7)
    rewards = jnp.asarray(rng.normal(size=(M, S)), dtype)
    demos = []
    for i, m in enumerate(ms):
        s, a = pc.sample_demos(m, T, 32, seed=100 + i)
        demos.append(mj.Demonstrations(jnp.asarray(s), jnp.asarray(a)))
    stack = lambda xs: jax.tree_util.tree_map(lambda *l: jnp.stack(l), *xs)  # noqa: E731
    if case == "sweep":
        items = [(mdps[0], rewards[i], demos[0]) for i in range(M)]
        return mdps[0], rewards, demos[0], items, (None, 0, None)
    items = [(mdps[i], rewards[i], demos[i]) for i in range(M)]
    return stack(mdps), rewards, stack(demos), items, (0, 0, 0)


def pass_fn(mdp, r, demos):
    del demos
    sv = mj.soft_value_iteration(mdp, r, horizon=T)
    return mj.state_visitation(mdp, sv.policy)


def grad_fn(mdp, r, demos):
    return jax.grad(lambda x: mj.log_likelihood(mdp, x, demos, horizon=T))(r)


def run_case(case, S, M, dtype, exp_s, reps):
    mdp, rewards, demos, items, axes = build(case, S, M, dtype)
    rows = []
    for what, fn in (("pass", pass_fn), ("grad", grad_fn)):
        single = jax.jit(fn)
        t0 = time.perf_counter()
        single.lower(*items[0]).compile()
        c_single = time.perf_counter() - t0
        args = (mdp, rewards, demos)
        compiled, c_vmap_compile = pc.compile_fn(jax.vmap(fn, in_axes=axes), args)
        mem = compiled.memory_analysis()
        mem_b = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes) if mem else 0

        def loop():
            return [single(*it) for it in items]

        loop_reps = max(1, min(reps, int(2.0 / max(1e-3, _timed(loop)))))
        t_loop, c_loop = median_times(loop, (), loop_reps)
        t_vmap, c_vmap = median_times(compiled, args, reps)
        ref = jnp.stack(loop())
        err = float(jnp.max(jnp.abs(compiled(*args) - ref)))
        exps = T * S * A * M
        rows.append(dict(case=case, S=S, M=M, what=what, loop=t_loop, vmap=t_vmap, speedup=t_loop / t_vmap,
                         cpu_loop=c_loop, cpu_vmap=c_vmap, cpu_speedup=c_loop / max(c_vmap, 1e-9),
                         compile=(c_single, c_vmap_compile), err=err, exp_frac=exps * exp_s / t_vmap, mem=mem_b))
        print(_fmt(rows[-1]), flush=True)
    return rows


def _ms(t):
    return f"{t * 1e3:9.2f} ms" if t < 10 else f"{t:9.2f} s "


HEADER = ("| case  | S       | M    | what | loop (wall) | vmap (wall) | vmap vs loop | loop (CPU)  | vmap (CPU)  "
          "| vmap vs loop (CPU) | compile single/vmap | agreement | exp frac | mem (vmap) |\n"
          "|-------|---------|------|------|-------------|-------------|--------------|-------------|-------------"
          "|--------------------|---------------------|-----------|----------|------------|")


def _fmt(r):
    return (f"| {r['case']:5} | {r['S']:7} | {r['M']:4} | {r['what']} | {_ms(r['loop'])} | {_ms(r['vmap'])}  "
            f"| {r['speedup']:11.2f}x | {_ms(r['cpu_loop'])} | {_ms(r['cpu_vmap'])} | {r['cpu_speedup']:17.2f}x "
            f"| {r['compile'][0]:6.2f} / {r['compile'][1]:6.2f} s     | "
            f"{r['err']:9.1e} | {100 * r['exp_frac']:7.0f}% | {r['mem'] / 2**20:6.0f} MiB |")


def crossover(dtype, reps):
    """Stacked MDPs: jax.vmap of the pass (sparse dynamics: the block-diagonal kernels) vs a
    lax.map of the whole pass (what a user can write instead) vs the loop, median wall and CPU ms."""
    print("\n# stacked MDPs, pass: jax.vmap (block-diagonal) vs lax.map of the whole pass vs the loop; "
          "median wall ms (CPU ms of this process, all threads)")
    print("| S | M | vmap | lax.map of the pass | loop | vmap vs loop (wall) |\n|---|---|---|---|---|---|")
    for S in (64, 256, 1024, 4096):
        for M in (16, 64, 256):
            if S * M > 2**18:
                continue
            mdp, rewards, demos, items, axes = build("mdps", S, M, dtype)
            vm = jax.jit(jax.vmap(pass_fn, in_axes=axes))
            mapped = jax.jit(lambda m, r, d: jax.lax.map(lambda x: pass_fn(*x), (m, r, d)))
            single = jax.jit(pass_fn)
            t = [median_times(f, a, reps) for f, a in
                 ((vm, (mdp, rewards, demos)), (mapped, (mdp, rewards, demos)),
                  (lambda: [single(*it) for it in items], ()))]
            cells = " | ".join(f"{w * 1e3:.1f} ({c * 1e3:.1f})" for w, c in t)
            print(f"| {S} | {M} | {cells} | {t[2][0] / t[0][0]:.2f}x |", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="three small cases")
    g.add_argument("--full", action="store_true", help="S in {256, 1024, 4096, 16384} x M in {16, 64, 256}")
    p.add_argument("--only", choices=("sweep", "mdps"), help="one kind of batch")
    p.add_argument("--crossover", action="store_true", help="also time stacked MDPs: vmap vs lax.map of the whole pass")
    p.add_argument("--reps", type=int, default=5, help="timed calls per vmap measurement")
    args = p.parse_args(argv)
    profile = "quick" if args.quick else "full" if args.full else "default"
    dtype = jnp.float32
    t_start = time.perf_counter()
    e_ns = exp_ns(dtype)
    print(f"# benchmarks/batched.py, profile={profile}, jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"{pc.load_note()}; exp throughput {e_ns:.2f} ns per float32 exp")
    print(f"# sparse MDPs, A = {A}, B = {B}, T = {T}, float32; loop = one jitted single call per batch element\n")
    print(HEADER)
    rows = []
    for case, S, M in PROFILES[profile]:
        if args.only and case != args.only:
            continue
        rows += run_case(case, S, M, dtype, e_ns * 1e-9, args.reps)
    if args.crossover:
        crossover(dtype, args.reps)
    print(f"\n# total {time.perf_counter() - t_start:.0f} s; {pc.load_note()}; peak RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB")
    for key, target in TARGETS.items():
        got = [r for r in rows if (r["case"], r["S"], r["M"]) == key and r["what"] == "pass"]
        if got:
            r = got[0]
            ok = r["speedup"] >= target and r["err"] <= 1e-5
            print(f"# target {key[0]} S = {key[1]}, M = {key[2]}: vmap {r['speedup']:.2f}x the loop in wall time "
                  f"({r['cpu_speedup']:.2f}x in CPU time; target >= {target}x), agreement {r['err']:.1e} (<= 1e-5): "
                  f"{'MET' if ok else 'NOT MET'}")


if __name__ == "__main__":
    main()
