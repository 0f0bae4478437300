"""Benchmark: batched runs against a loop of single jitted calls, for the two kinds of batch.

    python3 benchmarks/batched.py [--quick | --targets | --full] [--only sweep|mdps] [--crossover]
    PYTHONPATH=<other checkout> python3 benchmarks/batched.py ...   # A/B another version

* **sweep**: one sparse MDP (A = 4, B = 4, T = 50, float32), M rewards: the batch a
  hyperparameter sweep makes.
* **mdps**: M different sparse MDPs of one shape, stacked.

Each case times three ways of running the batch: the **loop** (a Python loop of one jitted single
call per batch element: what a user writes without vmap), **jax.vmap** of the plain functions
(``jax.jit(jax.vmap(...))``: JAX's own batching rules), and **mj.batched** (the explicit-batch
kernels: batch-innermost planes on a shared MDP, one block-diagonal MDP for a stack). **pass** =
``soft_value_iteration`` + ``state_visitation``; **grad** = the gradient of the log-likelihood
w.r.t. the state reward (32 demonstrations per MDP). With ``--targets`` (and the default
profile) it also times ``jax.vmap(jax.hessian(log_likelihood))`` over 16 linear-reward weight
vectors against a loop of jitted single Hessians. Times are medians after a warm-up call, each
``block_until_ready``, in wall time and in this process's CPU time (all threads: the steadier
figure on a shared machine); compile time (``lower().compile()``) apart. Agreement = max
|batched - loop| over both batched ways, of the visitation (pass) or the gradient (grad).
``exp frac`` = (the pass's one exp per (t, s, a, batch element) at this machine's measured exp
throughput) / the faster batched time: the fraction of the exp-bound limit reached. ``mem`` = the
compiled vmap program's argument + output + temporary bytes (``memory_analysis``); the process's
peak RSS is printed at the end. ``--crossover`` times the stacked-MDP pass under ``jax.vmap``
against a ``lax.map`` of the whole pass and the loop.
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

import jax
import jax.numpy as jnp
import numpy as np

import _peer_common as pc
import maxent_jax as mj

A, B, T = 4, 4, 50
PROFILES = {
    # (case, S, M)
    "quick": [("sweep", 256, 16), ("sweep", 4096, 64), ("mdps", 256, 64)],
    "targets": [("sweep", 4096, 64), ("mdps", 256, 256)],
    "default": [
        ("sweep", 256, 64),
        ("sweep", 1024, 64),
        ("sweep", 4096, 16),
        ("sweep", 4096, 64),
        ("sweep", 4096, 256),
        ("sweep", 16384, 64),
        ("mdps", 256, 16),
        ("mdps", 256, 64),
        ("mdps", 256, 256),
        ("mdps", 1024, 64),
        ("mdps", 4096, 16),
    ],
    "full": [(c, s, m) for c in ("sweep", "mdps") for s in (256, 1024, 4096, 16384) for m in (16, 64, 256)],
    # benchmarks/gpu.py runs these (sparse S up to 10^6, batches up to 4096; float32 policies of
    # M * T * S * A * 4 bytes: 6.4 GiB at S = 10^6, M = 8).
    "gpu": [
        ("sweep", 1024, 4096),
        ("sweep", 16384, 256),
        ("sweep", 100_000, 64),
        ("sweep", 1_000_000, 8),
        ("mdps", 256, 1024),
        ("mdps", 256, 4096),
    ],
    "gpu-smoke": [("sweep", 256, 32), ("mdps", 64, 16)],
}
# issue 16: (case, S, M) -> (what, target speed-up of the batched path over the loop, wall time)
TARGETS = {
    ("sweep", 4096, 64, "pass"): 1.5,
    ("sweep", 4096, 64, "grad"): 1.5,
    ("mdps", 256, 256, "pass"): 1.0,
    ("hessian", 4096, 16, "hessian"): 1.0,
}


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


def batched_pass_fn(stacked):
    def f(mdp, rewards, demos):
        del demos
        sv = mj.batched.soft_value_iteration(mdp, rewards, horizon=T, stacked=stacked)
        return mj.batched.state_visitation(mdp, sv.policy, stacked=stacked)

    return f


def batched_grad_fn(stacked):
    def f(mdp, rewards, demos):
        return jax.grad(lambda x: jnp.sum(mj.batched.log_likelihood(mdp, x, demos, horizon=T, stacked=stacked)))(
            rewards
        )

    return f


HESSIAN_K = 4  # reward weights of the Hessian case: r = features @ w, features [S, K]


def hessian_case(S, M, dtype, reps):
    """``jax.vmap(jax.hessian(f))`` over M weight vectors against a loop of jitted single
    Hessians, f = the log-likelihood of a linear reward on one sparse MDP."""
    mdp, _, demos, _, _ = build("sweep", S, M, dtype)
    feats = jnp.asarray(np.random.default_rng(3).normal(size=(S, HESSIAN_K)), dtype)
    ws = jnp.asarray(np.random.default_rng(4).normal(size=(M, HESSIAN_K)), dtype)

    def f(w):
        return mj.log_likelihood(mdp, feats @ w, demos, horizon=T)

    single = jax.jit(jax.hessian(f))
    vm = jax.jit(jax.vmap(jax.hessian(f)))
    t0 = time.perf_counter()
    vm.lower(ws).compile()
    c_vmap = time.perf_counter() - t0

    def loop():
        return [single(w) for w in ws]

    t_loop, c_loop = median_times(loop, (), reps)
    t_vmap, c_vm = median_times(vm, (ws,), reps)
    err = float(jnp.max(jnp.abs(vm(ws) - jnp.stack(loop()))))
    print(
        f"| hessian | {S} | {M} | loop {_ms(t_loop)} (CPU {_ms(c_loop)}) | vmap {_ms(t_vmap)} (CPU {_ms(c_vm)}) "
        f"| {t_loop / t_vmap:.2f}x wall, {c_loop / max(c_vm, 1e-9):.2f}x CPU | compile {c_vmap:.2f} s "
        f"| agreement {err:.1e} |",
        flush=True,
    )
    return dict(case="hessian", S=S, M=M, what="hessian", speedup=t_loop / t_vmap, err=err)


def run_case(case, S, M, dtype, exp_s, reps):
    mdp, rewards, demos, items, axes = build(case, S, M, dtype)
    rows = []
    stacked = case == "mdps"
    for what, fn, bfn in (("pass", pass_fn, batched_pass_fn(stacked)), ("grad", grad_fn, batched_grad_fn(stacked))):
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
        b_compiled, c_b_compile = pc.compile_fn(bfn, args)
        t_b, c_b = median_times(b_compiled, args, reps)
        ref = jnp.stack(loop())
        err = max(float(jnp.max(jnp.abs(compiled(*args) - ref))), float(jnp.max(jnp.abs(b_compiled(*args) - ref))))
        exps = T * S * A * M
        rows.append(
            dict(
                case=case,
                S=S,
                M=M,
                what=what,
                loop=t_loop,
                vmap=t_vmap,
                speedup=t_loop / t_vmap,
                cpu_loop=c_loop,
                cpu_vmap=c_vmap,
                cpu_speedup=c_loop / max(c_vmap, 1e-9),
                batched=t_b,
                cpu_batched=c_b,
                b_speedup=t_loop / t_b,
                b_cpu_speedup=c_loop / max(c_b, 1e-9),
                compile=(c_single, c_vmap_compile, c_b_compile),
                err=err,
                exp_frac=exps * exp_s / min(t_vmap, t_b),
                mem=mem_b,
            )
        )
        print(_fmt(rows[-1]), flush=True)
    return rows


def _ms(t):
    return f"{t * 1e3:9.2f} ms" if t < 10 else f"{t:9.2f} s "


HEADER = (
    "| case  | S       | M    | what | loop (wall) | jax.vmap (wall) | mj.batched (wall) | vmap / batched vs loop "
    "(wall) | vmap / batched vs loop (CPU) | compile single/vmap/batched | agreement | exp frac | mem (vmap) |\n"
    "|-------|---------|------|------|-------------|-----------------|-------------------|------------------------"
    "-------|------------------------------|-----------------------------|-----------|----------|------------|"
)


def _fmt(r):
    c = r["compile"]
    return (
        f"| {r['case']:5} | {r['S']:7} | {r['M']:4} | {r['what']} | {_ms(r['loop'])} | {_ms(r['vmap'])}      "
        f"| {_ms(r['batched'])}        | {r['speedup']:6.2f}x / {r['b_speedup']:6.2f}x               "
        f"| {r['cpu_speedup']:6.2f}x / {r['b_cpu_speedup']:6.2f}x              "
        f"| {c[0]:5.2f} / {c[1]:5.2f} / {c[2]:5.2f} s        | "
        f"{r['err']:9.1e} | {100 * r['exp_frac']:7.0f}% | {r['mem'] / 2**20:6.0f} MiB |"
    )


def crossover(dtype, reps):
    """Stacked MDPs: jax.vmap of the pass (sparse dynamics: the block-diagonal kernels) vs a
    lax.map of the whole pass (what a user can write instead) vs the loop, median wall and CPU ms."""
    print(
        "\n# stacked MDPs, pass: jax.vmap (block-diagonal) vs lax.map of the whole pass vs the loop; "
        "median wall ms (CPU ms of this process, all threads)"
    )
    print("| S | M | vmap | lax.map of the pass | loop | vmap vs loop (wall) |\n|---|---|---|---|---|---|")
    for S in (64, 256, 1024, 4096):
        for M in (16, 64, 256):
            if S * M > 2**18:
                continue
            mdp, rewards, demos, items, axes = build("mdps", S, M, dtype)
            vm = jax.jit(jax.vmap(pass_fn, in_axes=axes))
            mapped = jax.jit(lambda m, r, d: jax.lax.map(lambda x: pass_fn(*x), (m, r, d)))
            single = jax.jit(pass_fn)
            t = [
                median_times(f, a, reps)
                for f, a in (
                    (vm, (mdp, rewards, demos)),
                    (mapped, (mdp, rewards, demos)),
                    (lambda: [single(*it) for it in items], ()),
                )
            ]
            cells = " | ".join(f"{w * 1e3:.1f} ({c * 1e3:.1f})" for w, c in t)
            print(f"| {S} | {M} | {cells} | {t[2][0] / t[0][0]:.2f}x |", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="three small cases")
    g.add_argument("--targets", action="store_true", help="the cases issue 16 sets targets for (and the Hessian)")
    g.add_argument("--full", action="store_true", help="S in {256, 1024, 4096, 16384} x M in {16, 64, 256}")
    p.add_argument("--only", choices=("sweep", "mdps"), help="one kind of batch")
    p.add_argument("--crossover", action="store_true", help="also time stacked MDPs: vmap vs lax.map of the whole pass")
    p.add_argument("--reps", type=int, default=5, help="timed calls per vmap measurement")
    args = p.parse_args(argv)
    profile = "quick" if args.quick else "targets" if args.targets else "full" if args.full else "default"
    dtype = jnp.float32
    t_start = time.perf_counter()
    e_ns = exp_ns(dtype)
    print(
        f"# benchmarks/batched.py, profile={profile}, jax {jax.__version__} on {jax.devices()[0].platform}, "
        f"{pc.load_note()}; exp throughput {e_ns:.2f} ns per float32 exp"
    )
    print(f"# sparse MDPs, A = {A}, B = {B}, T = {T}, float32; loop = one jitted single call per batch element\n")
    print(HEADER)
    rows = []
    for case, S, M in PROFILES[profile]:
        if args.only and case != args.only:
            continue
        rows += run_case(case, S, M, dtype, e_ns * 1e-9, args.reps)
    if profile in ("targets", "default", "full"):
        print(
            "\n# jax.vmap(jax.hessian(log_likelihood)) over M linear-reward weight vectors (K = "
            f"{HESSIAN_K}) vs a loop of jitted single Hessians; median wall (CPU)"
        )
        rows.append(hessian_case(4096, 16, dtype, args.reps))
    if args.crossover:
        crossover(dtype, args.reps)
    print(
        f"\n# total {time.perf_counter() - t_start:.0f} s; {pc.load_note()}; peak RSS "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB"
    )
    for (case, S, M, what), target in TARGETS.items():
        got = [r for r in rows if (r["case"], r["S"], r["M"], r["what"]) == (case, S, M, what)]
        if got:
            r = got[0]
            speed = r.get("b_speedup", r["speedup"])
            ok = speed >= target and r["err"] <= 1e-4
            via = "mj.batched" if "b_speedup" in r else "jax.vmap"
            print(
                f"# target {case} S = {S}, M = {M}, {what}: {via} {speed:.2f}x the loop in wall time "
                f"(jax.vmap {r['speedup']:.2f}x; target >= {target}x), agreement {r['err']:.1e}: "
                f"{'MET' if ok else 'NOT MET'}"
            )


if __name__ == "__main__":
    main()
