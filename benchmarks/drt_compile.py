"""Compile time of the route model's objective on eclipse-sumo's DRT map, with the defaults.

    python3 benchmarks/drt_compile.py

``maxent_jax.routing.objective_fn`` (``log_likelihood`` with per-trip goals, ``method=
"ziebart2008"``, ``boundary="goal"``, ``goal_batch_size="auto"``, ``checkpoint_every="auto"``)
on 200 simulated trips: the first call (tracing + compilation + one step) and the next call (one
step), wall clock; their difference is the compilation.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax.routing import drivers, features, maxent, network


def main():
    net = network.load_sumo()
    f = features.route_features(net)
    dr = drivers.simulate_drivers(f, num_drivers=4, seed=0)
    trips = drivers.simulate_trips(net, f, dr, num_trips=200, model="perturbed", seed=0)
    value_and_grad, T = maxent.objective_fn(net, f, trips)
    theta = jnp.asarray(maxent.initial_costs(f))
    t = time.perf_counter()
    jax.block_until_ready(value_and_grad(theta))
    first = time.perf_counter() - t
    steps = []
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(value_and_grad(theta))
        steps.append(time.perf_counter() - t)
    step = float(np.median(steps))
    G = np.unique([int(r[-1]) for r in trips.routes]).size if hasattr(trips, "routes") else None
    print(
        f"DRT map: {net.num_segments} segments, {len(trips.num_steps)} trips"
        + (f" to {G} destinations" if G else "")
        + f", T = {T}"
    )
    print(
        f"first call (compile + one step) {first:.2f} s, then {step:.3f} s per step: compilation ~{first - step:.2f} s"
    )


if __name__ == "__main__":
    main()
