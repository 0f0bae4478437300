"""One MaxEnt gradient step over a batch of destinations on the 300,000-segment synthetic city.

    python3 benchmarks/routing_scale.py                      # 300k segments, 8 destinations
    python3 benchmarks/routing_scale.py --segments 20000 --engine both

Reports: network build, features, trip simulation, compile (first call) and steady-state time of
one gradient step (``fast`` engine: Algorithm 1, one backward + one forward pass per distinct
destination; ``core``: maxent_jax SparseMDP + trajectory_log_probs + jax.grad, vmapped over
trips), and the process's peak resident memory after each stage. Wall time depends on how many
cores are free; the process CPU time (all threads) is reported beside it.
"""

import argparse
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax.routing import city, drivers, features, maxent


def peak_gib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--segments", type=int, default=300_000, help="target number of segments")
    p.add_argument("--destinations", type=int, default=8, help="trips (one per destination)")
    p.add_argument("--min-steps", type=int, default=60, help="shortest trip, moves")
    p.add_argument("--max-steps", type=int, default=120, help="longest trip, moves")
    p.add_argument("--engine", choices=("fast", "core", "both"), default="fast",
                   help="which gradient to time")
    p.add_argument("--repeats", type=int, default=2, help="timed calls after the first")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    args = p.parse_args(argv)
    rows = []
    t = time.perf_counter()
    net = city.city_for_size(args.segments, seed=args.seed)
    rows.append(("build city", time.perf_counter() - t))
    t = time.perf_counter()
    f = features.route_features(net)
    rows.append(("features [S, A, K]", time.perf_counter() - t))
    print(f"{net.name}: {net.num_segments} segments, {net.num_transitions} transitions, "
          f"A = {f.successors.shape[1]}, K = {f.num_features}", flush=True)
    t = time.perf_counter()
    dr = drivers.simulate_drivers(f, num_drivers=4, seed=args.seed)
    trips = drivers.simulate_trips(net, f, dr, num_trips=args.destinations,
                                   min_steps=args.min_steps, max_steps=args.max_steps,
                                   model="perturbed", seed=args.seed, max_tries=200)
    rows.append((f"simulate {args.destinations} trips (Dijkstra)", time.perf_counter() - t))
    batch, T = maxent.make_batch(trips, net, f)
    print(f"trips: {len(trips)}, distinct destinations {int(batch.unique_goals.size)}, "
          f"moves {int(trips.num_steps.min())}..{int(trips.num_steps.max())}, horizon T = {T}",
          flush=True)
    theta = jnp.asarray(maxent.initial_costs(f))
    engines = ("fast", "core") if args.engine == "both" else (args.engine,)
    grads = {}
    for eng in engines:
        if eng == "fast":
            succ, mask, F = (jnp.asarray(f.successors), jnp.asarray(f.mask),
                             jnp.asarray(f.features))
            preds = jnp.asarray(maxent.predecessors(f.successors, f.mask))
            def call():
                return maxent.fast_objective(theta, succ, mask, preds, F, batch, horizon=T)
        else:
            mdp = maxent.route_mdp(f)
            def call():
                return maxent.core_objective(theta, mdp, batch, horizon=T)
        t = time.perf_counter()
        out = jax.block_until_ready(call())
        rows.append((f"{eng}: first gradient step (compile + run)", time.perf_counter() - t))
        times, cpu = [], []
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            out = jax.block_until_ready(call())
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        rows.append((f"{eng}: gradient step, wall (best of {args.repeats})", min(times)))
        rows.append((f"{eng}: gradient step, process CPU time (best of {args.repeats})",
                     min(cpu)))
        rows.append((f"{eng}: peak RSS so far [GiB]", peak_gib()))
        grads[eng] = np.asarray(out[1])
        print(f"{eng}: mean log-prob {float(out[0]):.3f}, |grad| {np.linalg.norm(out[1]):.4f}",
              flush=True)
    if len(grads) == 2:
        print("max |grad_fast - grad_core| =", float(np.abs(grads["fast"] - grads["core"]).max()))
    print(f"\n| stage ({net.num_segments} segments, {net.num_transitions} transitions, "
          f"{len(trips)} destinations, T = {T}) | seconds / GiB |")
    print("| --- | ---: |")
    for name, v in rows:
        print(f"| {name} | {v:.2f} |")
    print(f"\njax {jax.__version__}, backend {jax.default_backend()}, "
          f"devices {jax.device_count()}")


if __name__ == "__main__":
    main()
