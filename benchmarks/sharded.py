"""Benchmark: the log-likelihood and its gradient with the state axis split over 8 host devices.

    python3 benchmarks/sharded.py [--sizes 4096 16384 65536] [--repeats 5] [--devices 8]

One sparse MDP (A = 4, B = 4, T = 50, float32, 32 demonstrations of the uniform policy) per size
S, and ``jax.value_and_grad`` of ``log_likelihood`` with respect to the state reward, timed three
ways in this one process:

* **sharded, kernels**: ``sharding.shard_states`` over ``--devices`` simulated CPU devices
  (``--xla_force_host_platform_device_count``, set here before jax starts), the native kernels
  on: each device runs them on its S / n rows (``maxent_jax/_spmd.py``);
* **sharded, jnp**: the same program with ``MAXENT_JAX_NATIVE=0`` (read when a program is
  lowered): the jnp backups, which XLA's SPMD partitioner splits;
* **one device, kernels**: the unsharded program on one device, the peer.

Times are medians of ``--repeats`` calls after a warm-up call, each ``block_until_ready``, in
wall time and in this process's CPU time (all threads); compile time (``lower().compile()``)
apart. ``kernels`` counts the native kernels' custom calls in the compiled program, and
``rows`` the state rows of the largest per-state operand they take (S / n where the kernels
split the work; S on one device). ``agreement`` = max |sharded - one device| of the gradient,
relative to its largest entry. Each way compiles its own function: jax caches a lowering by the
function and its arguments, not by ``MAXENT_JAX_NATIVE``.

Simulated devices share this machine's cores: the sharded program cannot beat one device here,
and the figures say what the partitioning costs (collectives, one thread per device) rather than
what several real devices would gain.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

_parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
_parser.add_argument("--sizes", type=int, nargs="+", default=[4096, 16384, 65536])
_parser.add_argument("--repeats", type=int, default=5)
_parser.add_argument("--devices", type=int, default=8)
_parser.add_argument("--horizon", type=int, default=50)
ARGS = _parser.parse_args()

# The device count must be in XLA_FLAGS before jax creates its CPU backend.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _peer_common as pc
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

import maxent_jax as mj
from maxent_jax import _kernels, _spmd, sharding

A, B, N = 4, 4, 32


def kernel_rows(hlo: str):
    """(number of kernel calls, the largest state axis among their operands of two or more
    dimensions: reward, successors, ..., whose states are last) in a compiled program."""
    calls = _spmd.kernel_calls(hlo)
    rows = [s[-1] for _, _, ins in calls for _, s in ins if len(s) >= 2]
    return len(calls), max(rows, default=0)


def wall_and_cpu(compiled, args, reps):
    """(median wall time, median CPU time of this process) of ``reps`` calls after a warm-up call."""
    jax.block_until_ready(compiled(*args))
    walls, cpus = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus))


def case(S, T, devices, reps):
    m = pc.make_mdp("sparse", S, seed=0, num_actions=A)
    mdp = pc.jax_mdp(m, jnp.float32)
    s, a = pc.sample_demos(m, T, N, seed=1)
    demos = mj.Demonstrations(jnp.asarray(s), jnp.asarray(a))
    r = jnp.asarray(np.random.default_rng(2).normal(size=S), jnp.float32)

    mesh = sharding.batch_mesh(jax.devices()[:devices])
    sharded = sharding.shard_states(mdp, mesh)
    r_sharded = jax.device_put(r, NamedSharding(mesh, P(sharding.AXIS)))
    rows = []
    ref = None
    for name, native, args in (
        ("one device, kernels", "1", (mdp, r)),
        ("sharded, kernels", "1", (sharded, r_sharded)),
        ("sharded, jnp", "0", (sharded, r_sharded)),
    ):
        os.environ["MAXENT_JAX_NATIVE"] = native

        def f(mdp, r):  # a new function each time: jax's caches would reuse another way's lowering
            return jax.value_and_grad(lambda x: mj.log_likelihood(mdp, x, demos, horizon=T))(r)

        t0 = time.perf_counter()
        compiled = jax.jit(f).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        calls, kernel_state_rows = kernel_rows(compiled.as_text())
        wall, cpu = wall_and_cpu(compiled, args, reps)
        _, grad = compiled(*args)
        grad = np.asarray(grad)
        if ref is None:
            ref = grad
        rows.append(
            {
                "S": S,
                "way": name,
                "wall": pc.fmt_time(wall),
                "cpu": pc.fmt_time(cpu),
                "compile": f"{compile_s:.1f} s",
                "kernels": calls,
                "rows": kernel_state_rows or "-",
                "agreement": f"{np.max(np.abs(grad - ref)) / np.max(np.abs(ref)):.1e}",
            }
        )
        print(f"  S = {S}, {name}: {pc.fmt_time(wall)} wall, {pc.fmt_time(cpu)} CPU, {calls} kernel calls", flush=True)
    os.environ.pop("MAXENT_JAX_NATIVE", None)
    return rows


def main():
    if jax.device_count() < ARGS.devices:
        raise SystemExit(f"{jax.device_count()} devices, {ARGS.devices} asked for")
    print(
        f"jax {jax.__version__}, {jax.device_count()} CPU devices on {os.cpu_count()} cores, "
        f"kernels {'available' if _kernels.available() else 'off'}, T = {ARGS.horizon}, A = {A}, B = {B}, "
        f"N = {N}, float32, median of {ARGS.repeats}"
    )
    rows = []
    for S in ARGS.sizes:
        if S % ARGS.devices:
            raise SystemExit(f"S = {S} does not split over {ARGS.devices} devices")
        rows += case(S, ARGS.horizon, ARGS.devices, ARGS.repeats)
    pc.print_table(
        rows,
        [
            ("S", "S"),
            ("way", "way"),
            ("wall", "wall"),
            ("cpu", "CPU"),
            ("compile", "compile"),
            ("kernels", "kernels"),
            ("rows", "rows"),
            ("agreement", "agreement"),
        ],
    )


if __name__ == "__main__":
    main()
