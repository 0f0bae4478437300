"""Benchmark: ``fit(..., restarts=K)`` (one vmap) vs a loop of K ``fit`` calls from the same starts.

    python3 benchmarks/restarts.py [--restarts 4] [--steps 100] [--demos 30] [--horizon 400]

Problem: ziebart2008 on the signalised intersection (``maxent_jax.envs.intersection``, a 50 m
route, light at 30 m, seen from 15 m; S = 66), where the objective has two optima (docs/api.md,
"When the objective is concave"). Each variant is timed twice: the first call includes
compilation, the second is the steady state; ``block_until_ready`` closes every timing; wall and
CPU seconds (``time.process_time``, all threads) are printed, CPU being the robust figure on a
shared machine. The script checks that the two give the same parameters.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
import numpy as np

import maxent_jax as mj
from _peer_common import timed_call as _timed
from maxent_jax.cli import positive_int
from maxent_jax.envs import intersection as ix
from maxent_jax.experiments.intersection import demonstrations


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--restarts", type=positive_int, default=4, help="K starts")
    p.add_argument("--steps", type=positive_int, default=100, help="Adam steps per start")
    p.add_argument("--demos", type=positive_int, default=30, help="demonstrations")
    p.add_argument("--horizon", type=positive_int, default=400, help="planning horizon")
    args = p.parse_args(argv)
    env = ix.intersection(ix.IntersectionConfig(route_length_m=50.0, light_m=30.0, view_distance_m=15.0))
    demos, _ = demonstrations(env, num=args.demos, horizon=args.horizon, seed=1)
    mdp = env.to_mdp()
    opts = dict(horizon=args.horizon, method="ziebart2008", learning_rate=0.1, steps=args.steps)
    key = jax.random.PRNGKey(1)

    def vmapped():
        return mj.fit(mdp, demos, restarts=args.restarts, restart_scale=2.0, key=key, **opts)

    starts = vmapped().restarts.starts  # the same starts for the loop (not timed)

    def loop():
        return [mj.fit(mdp, demos, params=starts[k], **opts).params for k in range(args.restarts)]

    print(
        f"{platform.processor() or platform.machine()}, jax {jax.__version__}, "
        f"{jax.devices()[0].device_kind}; S = {mdp.num_states}, T = {args.horizon}, "
        f"{args.demos} demonstrations, K = {args.restarts}, {args.steps} steps"
    )
    jax.clear_caches()
    rows = {}
    for name, f in (("restarts (one vmap)", vmapped), (f"loop of {args.restarts} fit calls", loop)):
        out1, w1, c1 = _timed(f)
        out2, w2, c2 = _timed(f)
        rows[name] = out2
        print(f"{name:24s} first call {w1:7.2f} s wall / {c1:7.2f} s CPU;  steady {w2:7.2f} s wall / {c2:7.2f} s CPU")
    res, loop_params = rows["restarts (one vmap)"], rows[f"loop of {args.restarts} fit calls"]
    diff = float(np.max(np.abs(np.asarray(res.restarts.params) - np.stack(loop_params))))
    print(
        f"max |params(vmap) - params(loop)| = {diff:.2g}; best start {int(res.restarts.best)}, "
        f"log-likelihoods {np.round(np.asarray(res.restarts.log_likelihood), 2).tolist()}"
    )


if __name__ == "__main__":
    main()
