"""RHIP's cost against its planning horizon H on one synthetic city: one gradient step and one
forward pass of the goal-conditioned log-likelihood (``boundary="shortest_path"``,
``receding=True``, ``method="ziebart2008"``, the defaults otherwise) per H.

    python3 benchmarks/rhip_cost.py                           # 20,000 segments, H = 1 2 3 5
    python3 benchmarks/rhip_cost.py --segments 5000 --horizons 1 2 10

Prints, per H, the first call's wall time (compile + run) and the process CPU time of the
following calls (median and every call; CPU time, because this machine is shared). Issue 19
saw H = 2 cost 2.5-4x more per step than H = 1 or H = 5 in the routes experiment; this script
isolates the likelihood from the fit around it. (The cause was in the fit: L-BFGS trial points
with negative route costs, where the shortest-path boundary ran max_iterations sweeps; see
docs/routing.md, "The H = 2 outlier, found".)
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import maxent_jax as mj
from maxent_jax.routing import city, drivers, features, maxent


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--segments", type=int, default=20_000, help="target number of segments")
    p.add_argument("--trips", type=int, default=16, help="simulated trips")
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 3, 5], help="RHIP's H")
    p.add_argument("--repeats", type=int, default=3, help="timed calls after the first")
    args = p.parse_args(argv)
    net = city.city_for_size(args.segments, seed=0)
    f = features.route_features(net)
    dr = drivers.simulate_drivers(f, num_drivers=4, seed=0)
    trips = drivers.simulate_trips(
        net, f, dr, num_trips=args.trips, min_steps=20, max_steps=40, model="perturbed", seed=0, max_tries=200
    )
    mdp = maxent.route_mdp(f)
    theta = jnp.asarray(maxent.initial_costs(f))
    print(f"{net.num_segments} segments, {net.num_transitions} transitions, {len(trips)} trips", flush=True)
    print("| H | call | first call, wall [s] | CPU per call, median [s] | every call [s] |")
    print("| ---: | --- | ---: | ---: | --- |")
    for H in args.horizons:
        batch, _ = maxent.make_batch(trips, net, f, horizon=H, receding=True)
        demos = mj.Demonstrations(batch.states, batch.actions, batch.lengths, goals=batch.goals)

        def objective(th, mdp, H=H, demos=demos):
            reward = -jnp.einsum("sak,k->sa", mdp.features, th)
            return mj.log_likelihood(
                mdp, reward, demos, horizon=H, method="ziebart2008", boundary="shortest_path", receding=True
            )

        for name, fn in (("gradient", jax.jit(jax.value_and_grad(objective))), ("forward", jax.jit(objective))):
            t = time.perf_counter()
            jax.block_until_ready(fn(theta, mdp))
            first = time.perf_counter() - t
            cpu = []
            for _ in range(args.repeats):
                c = time.process_time()
                jax.block_until_ready(fn(theta, mdp))
                cpu.append(time.process_time() - c)
            print(
                f"| {H} | {name} | {first:.2f} | {np.median(cpu):.2f} | {', '.join(f'{x:.2f}' for x in cpu)} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
