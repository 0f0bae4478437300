"""highway-env benchmark: expert vs MaxEnt-IRL agent vs random vs always-IDLE on held-out episodes.

    python3 benchmarks/highway.py                       # 10 training, 50 evaluation episodes
    python3 benchmarks/highway.py --eval-episodes 100 --json /tmp/highway.json

Runs ``maxent_jax.experiments.highway.run`` (see that module and docs/driving_highway.md), prints
the learned weights beside highway-env's, the timings (the IRL fit once with compilation and once
compiled) and the table of collision rate, mean speed, right-lane share and return under
highway-env's reward, and writes docs/img/highway_metrics.png and docs/img/highway_frames.png.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from maxent_jax.envs import highway as hw
from maxent_jax.experiments import highway as exp

ROOT = pathlib.Path(__file__).resolve().parents[1]
LABELS = {
    "crashed": "collision rate",
    "mean_speed": "mean speed (m/s)",
    "right_lane_share": "right-lane share",
    "return": "return (highway-env reward)",
}


def plot_metrics(results: dict, path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3))
    for ax, (key, label) in zip(axes, LABELS.items()):
        mean = [results[n][key] for n in names]
        se = [results[n][key + "_se"] for n in names]
        ax.bar(names, mean, yerr=se, capsize=3, color=["C2", "C0", "C7", "C1"][: len(names)])
        ax.set_title(label, fontsize=10)
        ax.tick_params(axis="x", labelsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_frames(weights, discount: float, seed: int, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = exp.make_env(render_mode="rgb_array")
    rec = hw.drive(
        env, hw.reward_policy(weights, discount=discount), seed=seed, discount=discount, render=True, max_steps=12
    )
    env.close()
    idx = np.linspace(0, len(rec.frames) - 1, 4).astype(int)
    fig, axes = plt.subplots(len(idx), 1, figsize=(8, 1.5 * len(idx)))
    for ax, i in zip(axes, idx):
        ax.imshow(rec.frames[i])
        ax.set_axis_off()
        act = hw.ACTIONS[rec.actions[i - 1]] if i > 0 else "start"
        ax.set_title(f"learned reward, step {i} ({act})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--train-episodes", type=int, default=10, help="expert demonstration episodes (default: %(default)s)"
    )
    p.add_argument("--eval-episodes", type=int, default=50, help="held-out episodes per policy (default: %(default)s)")
    p.add_argument("--steps", type=int, default=300, help="Adam steps of the fit (default: %(default)s)")
    p.add_argument("--discount", type=float, default=0.8, help="planner discount (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="first training seed (default: %(default)s)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the results as JSON")
    p.add_argument("--no-figures", action="store_true", help="do not write docs/img/highway_*.png")
    args = p.parse_args(argv)
    out = exp.run(
        train_episodes=args.train_episodes,
        eval_episodes=args.eval_episodes,
        steps=args.steps,
        discount=args.discount,
        seed=args.seed,
        time_compile=True,
    )
    names = out["feature_names"]
    sec = out["seconds"]
    print(
        f"demonstrations: {args.train_episodes} expert episodes, {out['decisions']} decisions "
        f"(= MDPs of {out['num_states']} states, horizon {out['horizon']})"
    )
    print(
        f"timings: record {sec['record']:.1f} s; fit {args.steps} steps over the batch "
        f"{sec['fit']:.1f} s with compilation, {sec['fit_run']:.1f} s compiled; evaluation "
        + ", ".join(f"{k[5:]} {v:.0f} s" for k, v in sec.items() if k.startswith("eval_"))
    )
    print("| feature | highway-env weight | learned weight | learned / |learned| |")
    print("|---|---|---|---|")
    lw = np.asarray(out["learned_weights"])
    for n, w, l, u in zip(names, out["true_weights"], lw, lw / np.linalg.norm(lw)):
        print(f"| {n} | {w:+.2f} | {l:+.3f} | {u:+.3f} |")
    print(
        f"cosine(learned, highway-env) = {out['cosine_to_true']:.3f}; mean log-likelihood of the "
        f"expert's actions: learned {-out['loss_first_last'][1]:.4f}, highway-env weights "
        f"{out['log_likelihood_true_weights']:.4f}"
    )
    print(exp.format_table(out["results"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if not args.no_figures:
        img = ROOT / "docs" / "img"
        img.mkdir(parents=True, exist_ok=True)
        plot_metrics(
            out["results"],
            img / "highway_metrics.png",
            f"highway-fast-v0, {args.eval_episodes} held-out episodes per policy (mean ± s.e.)",
        )
        plot_frames(lw, args.discount, args.seed + 10_000, img / "highway_frames.png")
        print("wrote docs/img/highway_metrics.png, docs/img/highway_frames.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
