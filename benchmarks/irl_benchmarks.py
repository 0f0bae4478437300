"""Objectworld and binaryworld: expected value difference vs number of demonstrations,
linear vs deep (MLP) reward, as in Levine et al. 2011 and Wulfmeier et al. 2016.

    python3 benchmarks/irl_benchmarks.py                     # full: 32 x 32, 5 worlds, N = 8..128
    python3 benchmarks/irl_benchmarks.py --size 16 --worlds 2 --demos 8,32,128   # quicker

For each world (seeded), each number of demonstrations N and each reward model, demonstrations
of ``--length`` steps are sampled with ``maxent_jax.sample_demonstrations`` from the optimal
policy of the true reward (value iteration, discount ``--discount``, infinite horizon) from
uniformly random starts; ``maxent_jax.fit`` learns the reward (causal MaxEnt, infinite horizon,
same discount); EVD = ``maxent_jax.expected_value_difference`` under the true reward, from the
uniform start distribution. The table is printed, and the plot saved to
docs/img/irl_benchmarks_<world>.png (mean ± std over worlds, log-scaled N as in the papers).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def build(world: str, size: int, seed: int, num_objects: int):
    from maxent_jax.envs.binaryworld import binaryworld
    from maxent_jax.envs.objectworld import objectworld

    if world == "objectworld":
        return objectworld(size, num_objects=num_objects, seed=seed)
    if world == "binaryworld":
        return binaryworld(size, seed=seed)
    raise ValueError(f"unknown world {world!r}")


def one_world(world, size, seed, demo_counts, models, *, length, discount, steps, lr, l2, num_objects):
    import jax
    import jax.numpy as jnp

    import maxent_jax as mj

    env = build(world, size, seed, num_objects)
    mdp = env.to_mdp()
    true_r = jnp.asarray(env.reward, mdp.initial.dtype)
    expert = mj.value_iteration(mdp, true_r, horizon=None, discount=discount).policy  # [S, A]
    policy_t = jnp.broadcast_to(expert, (length,) + expert.shape)
    key = jax.random.PRNGKey(seed)
    rows = []
    all_demos = mj.sample_demonstrations(key, mdp, policy_t, num_trajectories=max(demo_counts))
    for n in demo_counts:
        demos = mj.Demonstrations(all_demos.states[:n], all_demos.actions[:n], all_demos.lengths[:n])
        for name, model in models.items():
            t0 = time.perf_counter()
            res = mj.fit(
                mdp,
                demos,
                horizon=None,
                discount=discount,
                reward_model=model,
                learning_rate=lr,
                steps=steps,
                l2=l2,
                key=jax.random.PRNGKey(seed + 7),
            )
            evd = float(mj.expected_value_difference(mdp, true_r, res.reward, horizon=None, discount=discount))
            rows.append(
                {
                    "world": world,
                    "seed": seed,
                    "demos": n,
                    "model": name,
                    "evd": evd,
                    "seconds": time.perf_counter() - t0,
                }
            )
    zero = float(mj.expected_value_difference(mdp, true_r, jnp.zeros_like(true_r), horizon=None, discount=discount))
    return rows, zero


def plot(rows, zero_evds, world, path, size):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6))
    for model, marker in (("linear", "o"), ("mlp", "s")):
        sel = [r for r in rows if r["model"] == model and r["world"] == world]
        if not sel:
            continue
        ns = sorted({r["demos"] for r in sel})
        mean = [np.mean([r["evd"] for r in sel if r["demos"] == n]) for n in ns]
        std = [np.std([r["evd"] for r in sel if r["demos"] == n]) for n in ns]
        ax.errorbar(
            ns,
            mean,
            yerr=std,
            marker=marker,
            capsize=3,
            label="MaxEnt (linear)" if model == "linear" else "Deep MaxEnt (MLP)",
        )
    ax.axhline(np.mean(zero_evds), color="grey", ls="--", lw=1, label="zero reward")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("number of demonstrations")
    ax.set_ylabel("expected value difference")
    ax.set_title(f"{world} {size}x{size}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds-kind", default="objectworld,binaryworld", help="comma-separated: objectworld, binaryworld")
    p.add_argument("--size", type=int, default=32, help="grid side (default 32, as in the papers)")
    p.add_argument("--worlds", type=int, default=5, help="random worlds (seeds) per point (default 5)")
    p.add_argument("--demos", default="8,16,32,64,128", help="comma-separated numbers of demonstrations")
    p.add_argument("--length", type=int, default=8, help="steps per demonstration (default 8)")
    p.add_argument("--objects", type=int, default=50, help="objects in an objectworld (default 50)")
    p.add_argument("--discount", type=float, default=0.9, help="discount (default 0.9)")
    p.add_argument("--steps", type=int, default=200, help="Adam steps per fit (default 200)")
    p.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (default 0.05)")
    p.add_argument("--l2", type=float, default=1e-3, help="L2 penalty on reward parameters (default 1e-3)")
    p.add_argument("--hidden", default="32,32", help="MLP hidden sizes (default 32,32)")
    p.add_argument("--out", default=os.path.join(ROOT, "docs", "img"), help="folder for the PNGs")
    p.add_argument("--json", default=None, help="also write all rows as JSON here")
    args = p.parse_args(argv)

    import maxent_jax as mj

    demo_counts = [int(x) for x in args.demos.split(",")]
    hidden = tuple(int(x) for x in args.hidden.split(",") if x)
    models = {"linear": mj.linear_reward(), "mlp": mj.mlp_reward(hidden)}
    all_rows = []
    for world in args.worlds_kind.split(","):
        rows, zeros = [], []
        for seed in range(args.worlds):
            r, z = one_world(
                world,
                args.size,
                seed,
                demo_counts,
                models,
                length=args.length,
                discount=args.discount,
                steps=args.steps,
                lr=args.lr,
                l2=args.l2,
                num_objects=args.objects,
            )
            rows += r
            zeros.append(z)
            print(
                f"{world} seed {seed}: " + ", ".join(f"{x['model']}@{x['demos']}={x['evd']:.3f}" for x in r), flush=True
            )
        print(
            f"\n{world} {args.size}x{args.size}, {args.worlds} worlds; EVD mean ± std "
            f"(zero reward: {np.mean(zeros):.3f})"
        )
        print(f"{'N':>5s} " + " ".join(f"{m:>16s}" for m in models))
        for n in demo_counts:
            cells = []
            for m in models:
                v = [x["evd"] for x in rows if x["demos"] == n and x["model"] == m]
                cells.append(f"{np.mean(v):8.3f} ± {np.std(v):5.3f}")
            print(f"{n:5d} " + " ".join(f"{c:>16s}" for c in cells))
        path = os.path.join(args.out, f"irl_benchmarks_{world}.png")
        plot(rows, zeros, world, path, args.size)
        print(f"plot: {path}\n")
        all_rows += rows
    if args.json:
        with open(args.json, "w") as f:
            json.dump(all_rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
