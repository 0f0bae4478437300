"""``routing_scale.py`` for two checkouts of maxent_jax, in alternating processes.

    git worktree add /tmp/old <commit>
    python3 benchmarks/routing_ab.py /tmp/old                 # 300k city, 8 destinations, 2 pairs
    python3 benchmarks/routing_ab.py /tmp/old --pairs 3 -- --destinations 1

This machine's speed drifts by tens of percent within minutes, so two versions of the engine
compare only in interleaved runs. Each run is a fresh process of this checkout's
``benchmarks/routing_scale.py`` (arguments after ``--`` are passed on) with the library imported
from the given checkout (its root first on ``PYTHONPATH``) or from this one; the pairs alternate
which one runs first. Prints, per run, the gradient step's process CPU and wall time (medians),
the first step (compile + run) and the peak RSS, and per pair the ratio new / old of the CPU time.
"""

import argparse
import os
import re
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
ROWS = {
    "cpu": r"gradient step, process CPU time \(median of \d+\) \[s\]",
    "wall": r"gradient step, wall \(median of \d+\) \[s\]",
    "first": r"first gradient step \(compile \+ run\), wall \[s\]",
    "rss": r"peak RSS of the process \[GiB\]",
}


def run(checkout, extra):
    env = dict(os.environ, PYTHONPATH=checkout + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(
        [sys.executable, os.path.join(HERE, "routing_scale.py"), *extra],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    got = {}
    for key, label in ROWS.items():
        m = re.search(r"\| " + label + r" \| ([0-9.]+) \|", out)
        if m is None:
            raise RuntimeError(f"routing_scale.py printed no row {label!r}:\n{out}")
        got[key] = float(m.group(1))
    return got


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("old", help="the other checkout's root (e.g. a git worktree)")
    p.add_argument("--pairs", type=int, default=2, help="pairs of runs")
    argv = sys.argv[1:] if argv is None else list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)  # after "--": routing_scale.py's own
    args, extra = p.parse_args(argv[:cut]), argv[cut + 1 :]
    versions = {"old": os.path.abspath(args.old), "new": ROOT}
    print(f"old: {versions['old']}\nnew: {versions['new']}\nrouting_scale.py {' '.join(extra)}\n")
    print("| pair | version | gradient step CPU [s] | wall [s] | first step, wall [s] | peak RSS [GiB] |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    ratios = []
    for k in range(args.pairs):
        order = ("old", "new") if k % 2 == 0 else ("new", "old")
        res = {}
        for name in order:
            res[name] = r = run(versions[name], extra)
            print(
                f"| {k + 1} | {name} | {r['cpu']:.2f} | {r['wall']:.2f} | {r['first']:.2f} | {r['rss']:.2f} |",
                flush=True,
            )
        ratios.append(res["new"]["cpu"] / res["old"]["cpu"])
    print("\nnew / old, gradient step CPU, per pair: " + ", ".join(f"{x:.2f}" for x in ratios))


if __name__ == "__main__":
    main()
