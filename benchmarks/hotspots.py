"""Time one peers.py case and list its hot spots (XLA fusions) from a profiler trace.

    python3 benchmarks/hotspots.py sparse 4096                # pass: min / median, top fusions
    python3 benchmarks/hotspots.py sparse 4096 --grad         # the log-likelihood gradient
    python3 benchmarks/hotspots.py sparse 256 --batch 256     # jax.vmap over 256 MDPs
    python3 benchmarks/hotspots.py dense 4096 --no-trace      # timing only
    PYTHONPATH=/path/to/other/checkout python3 benchmarks/hotspots.py ...   # A/B two versions

The MDPs, the pass and the gradient are those of peers.py (benchmarks/_peer_common.py), float32,
T = 50 unless --horizon. The trace (``jax.profiler.trace``) is summed by event name over a few
calls; the names are XLA fusions, mapped to source lines by ``--hlo FILE`` (the optimised HLO).
Profiling slows the calls down: compare fusions with each other, and times from the timing lines.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _peer_common as pc


def trace_summary(compiled, args, *, calls=5, top=25):
    """Total microseconds per call of each traced event, largest first."""
    import jax

    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(compiled(*args))
        (path,) = glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith("$"):
            total[e["name"]] += e.get("dur", 0)
            count[e["name"]] += 1
    return [(name, us / calls, count[name] // calls) for name, us in total.most_common(top)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=("sparse", "grid", "dense"))
    ap.add_argument("size", type=int, help="S (grid: the width)")
    ap.add_argument("--batch", type=int, default=0, help="vmap over this many MDPs")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--grad", action="store_true", help="profile the gradient instead of the pass")
    ap.add_argument("--reps", type=int, default=21)
    ap.add_argument("--no-trace", action="store_true")
    ap.add_argument("--hlo", default=None, help="write the optimised HLO text here")
    args = ap.parse_args(argv)

    import jax.numpy as jnp
    import maxent_jax as mx

    case = pc.jax_case(args.kind, args.size, horizon=args.horizon, dtype=jnp.float32, batch=args.batch)
    pass_fn, grad_fn, mdp, reward, demos = case.pass_fn, case.grad_fn, case.mdp, case.reward, case.demos
    print(f"# maxent_jax from {os.path.dirname(mx.__file__)}; {pc.load_note()}")
    for name, fn, fargs in (("pass", pass_fn, (mdp, reward)), ("grad", grad_fn, (mdp, reward, demos))):
        compiled, compile_s = pc.compile_fn(fn, fargs)
        med, low, _ = pc.time_calls(compiled, fargs, reps=args.reps, warmup=2)
        print(
            f"{args.kind} {args.size} batch={args.batch} T={args.horizon} {name}: "
            f"median {med * 1e3:.2f} ms, min {low * 1e3:.2f} ms, compile {compile_s:.2f} s"
        )
        if name != ("grad" if args.grad else "pass"):
            continue
        if args.hlo:
            with open(args.hlo, "w") as f:
                f.write(compiled.as_text())
        if not args.no_trace:
            print(f"  {'ms/call':>8}  {'count':>5}  event")
            for event, us, n in trace_summary(compiled, fargs):
                print(f"  {us / 1e3:8.2f}  {n:5d}  {event}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
