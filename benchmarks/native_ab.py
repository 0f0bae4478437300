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

    python3 benchmarks/native_ab.py --outputs       # what reading fewer outputs saves

--outputs times soft_value_iteration alone (the same MDP, kernels on) in programs that read its V
or its policy, each lowered with the policy kernel's dead-code rule (only the outputs read are
computed: `maxent_jax/_backup.py`, `_policy_dce`) and without it (V, π and log π computed, the
unread ones dropped afterwards), calls alternating; the outputs must be bitwise equal.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import _peer_common as pc

VARIANTS = {"xla": {"MAXENT_JAX_NATIVE": "0"}, "native1": {"MAXENT_JAX_THREADS": "1"}, "native": {}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=4096, help="S")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--calls", type=int, default=41, help="timed calls per variant")
    ap.add_argument("--outputs", action="store_true", help="the dead-code rule's A/B instead (see above)")
    args = ap.parse_args(argv)
    if args.outputs:
        return outputs_ab(args)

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
    print(
        f"S = {args.size}, A = 4, B = 4, T = {args.horizon}, float32; {args.calls} calls each, alternating; "
        f"{pc.load_note()}"
    )
    for name, ts in times.items():
        diff = np.abs(np.asarray(compiled[name](case.mdp, case.reward)) - ref).max()
        print(
            f"{name:8s} median {np.median(ts) * 1e3:7.3f} ms  min {np.min(ts) * 1e3:7.3f} ms  "
            f"{np.median(ts) / base:5.2f}x xla's  visitation differs by {diff:.1e}"
        )


def _alternate(compiled, call, calls):
    """Median seconds per call of each compiled function, the calls alternating."""
    import jax

    for f in compiled.values():
        for _ in range(3):
            jax.block_until_ready(call(f))
    times = {name: [] for name in compiled}
    order = list(compiled)
    for i in range(calls):
        for name in order if i % 2 else order[::-1]:
            t0 = time.perf_counter()
            jax.block_until_ready(call(compiled[name]))
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(ts)) for name, ts in times.items()}


def outputs_ab(args):
    import jax
    import jax.numpy as jnp
    from jax.interpreters import partial_eval as pe

    import maxent_jax as mj
    from maxent_jax import _backup

    case = pc.jax_case("sparse", args.size, horizon=args.horizon, dtype=jnp.float32)
    reads = {"v": lambda sv: sv.v, "policy": lambda sv: sv.policy}
    rule = pe.dce_rules[_backup._policy_p]
    compiled = {}
    for dce in (True, False):
        if dce:
            pe.dce_rules[_backup._policy_p] = rule
        else:
            del pe.dce_rules[_backup._policy_p]
        jax.clear_caches()
        for name, read in reads.items():
            fn = lambda m, r, read=read: read(mj.soft_value_iteration(m, r, horizon=args.horizon))  # noqa: E731
            compiled[name, dce] = jax.jit(fn).lower(case.mdp, case.reward).compile()
    pe.dce_rules[_backup._policy_p] = rule
    for name in reads:
        a, b = (np.asarray(compiled[name, dce](case.mdp, case.reward)) for dce in (True, False))
        assert np.array_equal(a, b), f"{name}: the dead-code rule changed the result"
    med = _alternate(compiled, lambda f: f(case.mdp, case.reward), args.calls)
    print(
        f"soft_value_iteration alone, S = {args.size}, A = 4, B = 4, T = {args.horizon}, float32, kernels on; "
        f"{args.calls} calls each, alternating; {pc.load_note()}"
    )
    for name in reads:
        on, off = med[name, True], med[name, False]
        print(
            f"reads {name:7s} only what is read {on * 1e3:7.3f} ms   V, π and log π {off * 1e3:7.3f} ms   "
            f"{on / off:5.2f}x"
        )


if __name__ == "__main__":
    main()
