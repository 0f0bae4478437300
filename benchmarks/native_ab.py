"""The native CPU kernels against XLA on peers.py's sparse pass, in one process, calls alternating.

    python3 benchmarks/native_ab.py                 # S = 4096, A = 4, B = 4, T = 50, float32
    python3 benchmarks/native_ab.py --size 1024 --calls 61

The pass is peers.py's (soft_value_iteration + state_visitation, jitted), compiled three times:
  xla      MAXENT_JAX_NATIVE=0: XLA's fusions and scatter throughout;
  native1  the kernels (soft_value_iteration's step, the forward step) on one thread
           (MAXENT_JAX_THREADS=1);
  native   the kernels in chunks on all of XLA's CPU threads (the default).
Both switches act when a program is lowered, so each variant is lowered afresh (jax.clear_caches()
in between). The variants run in turn, call after call, so that the shared machine's slow and fast
spells fall on all of them alike; medians and ratios to `xla` are printed, with the largest
difference of each variant's visitation from xla's (float32 roundings only).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import _peer_common as pc  # noqa: E402

VARIANTS = {"xla": {"MAXENT_JAX_NATIVE": "0"}, "native1": {"MAXENT_JAX_THREADS": "1"}, "native": {}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=4096, help="S")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--calls", type=int, default=41, help="timed calls per variant")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    case = pc.jax_case("sparse", args.size, horizon=args.horizon, dtype=jnp.float32)
    compiled, compile_s = {}, {}
    for name, env in VARIANTS.items():
        for key in ("MAXENT_JAX_NATIVE", "MAXENT_JAX_THREADS"):
            os.environ.pop(key, None)
        os.environ.update(env)
        jax.clear_caches()
        compiled[name], compile_s[name] = pc.compile_fn(case.pass_fn, (case.mdp, case.reward))
        calls = compiled[name].as_text().count("custom_call_target=")
        print(f"{name:8s} compiled in {compile_s[name]:.2f} s, {calls} native kernel(s) in the program")
    ref = np.asarray(compiled["xla"](case.mdp, case.reward))
    for name, f in compiled.items():
        for _ in range(3):
            jax.block_until_ready(f(case.mdp, case.reward))
    times = {name: [] for name in compiled}
    order = list(compiled)
    for i in range(args.calls):
        for name in order if i % 2 else order[::-1]:
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[name](case.mdp, case.reward))
            times[name].append(time.perf_counter() - t0)
    base = np.median(times["xla"])
    print(f"S = {args.size}, A = 4, B = 4, T = {args.horizon}, float32; {args.calls} calls each, alternating; "
          f"{pc.load_note()}")
    for name, ts in times.items():
        diff = np.abs(np.asarray(compiled[name](case.mdp, case.reward)) - ref).max()
        print(f"{name:8s} median {np.median(ts) * 1e3:7.3f} ms  min {np.min(ts) * 1e3:7.3f} ms  "
              f"{np.median(ts) / base:5.2f}x xla's  visitation differs by {diff:.1e}")


if __name__ == "__main__":
    main()
