"""The thesis' intersection, full run: weights, behaviour, scenario 2, what changes the finding.

    python3 benchmarks/intersection.py            # 199 demos, 1000 runs per agent, 4 variants

Runs ``maxent_jax.experiments.intersection.run`` for four settings (thesis features with the
thesis' data; demonstrations braking from several distances; the extra ``red_gap`` feature;
both), prints every table, the fit times (first call = compile + run, second call = run only),
writes benchmarks/out/intersection.json and the figures docs/img/intersection_*.png.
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

VARIANTS = {
    "thesis": dict(feature_names=("red", "distance"), brake_from="first_view"),
    "several": dict(feature_names=("red", "distance"), brake_from="several"),
    "red_gap": dict(feature_names=("red", "distance", "red_gap"), brake_from="first_view"),
    "red_gap+several": dict(feature_names=("red", "distance", "red_gap"), brake_from="several"),
}


def fit_timing(horizon, steps):
    """Seconds of one fit per method: first call (compiles) and a second identical call."""
    import jax

    import maxent_jax as mj
    from maxent_jax.envs import intersection as ix
    from maxent_jax.experiments import intersection as exp

    env = ix.intersection(ix.SCENARIO_1)
    demos, _ = exp.demonstrations(env, num=199, horizon=horizon)
    mdp = env.to_mdp()
    out = {}
    for method in ("ziebart2008", "causal"):
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            res = mj.fit(
                mdp,
                demos,
                horizon=horizon,
                method=method,
                params=jax.numpy.asarray([0.2, 0.2]),
                learning_rate=0.1,
                steps=steps,
            )
            jax.block_until_ready(res.params)
            times.append(time.perf_counter() - t0)
        out[method] = {
            "first_s": times[0],
            "second_s": times[1],
            "steps": steps,
            "per_step_ms": 1000 * times[1] / steps,
        }
    return out


def plots(results, outdir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from maxent_jax.envs import intersection as ix
    from maxent_jax.experiments import intersection as exp

    os.makedirs(outdir, exist_ok=True)
    # 1. Where each agent brakes at a red light, scenario 1.
    env2 = ix.intersection(ix.SCENARIO_1)
    rows = [("expert", ix.expert_policy(env2))]
    for variant in ("thesis", "several", "red_gap+several"):
        r = results[variant]
        env = ix.intersection(ix.SCENARIO_1, feature_names=r["features"])
        for method in ("ziebart2008", "causal"):
            w = r["learned"][method]["weights"]
            rows.append((f"{variant}: {method} lookahead", exp.lookahead_policy(env, w)))
            rows.append((f"{variant}: {method} planner", exp.planner_policy(env, w, horizon=r["horizon"])))
    cells = np.arange(env2.view_cell, env2.stop_cell + 1)
    grid = np.zeros((len(rows), cells.size))
    for i, (_, pol) in enumerate(rows):
        grid[i] = [pol[env2.state(c, ix.RED), ix.BRAKE] for c in cells]
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(rows) + 1.2))
    ax.imshow(
        grid,
        aspect="auto",
        cmap="Reds",
        vmin=0,
        vmax=1.3,
        extent=(cells[0] - 0.5, cells[-1] + 0.5, len(rows) - 0.5, -0.5),
    )
    ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
    ax.set_xlabel("position along the route (m) while a red light is observed; dark = brake")
    ax.set_title("Scenario 1: where each agent brakes at red (light at 60 m, seen from 30 m)", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(outdir, "intersection_brake_map.png"), dpi=120)
    plt.close(fig)

    # 2. Position over time of runs that met a red light: expert vs learned (thesis variant).
    r = results["thesis"]
    env = ix.intersection(ix.SCENARIO_1)
    fig, ax = plt.subplots(figsize=(6, 3.4))
    agents = [
        ("expert", ix.expert_policy(env), "k"),
        ("ziebart2008 lookahead", exp.lookahead_policy(env, r["learned"]["ziebart2008"]["weights"]), "C0"),
        ("causal planner", exp.planner_policy(env, r["learned"]["causal"]["weights"], horizon=r["horizon"]), "C1"),
    ]
    for name, pol, colour in agents:
        ro = ix.rollout(env, pol, num_runs=200, max_steps=400, seed=3)
        shown = 0
        for k in np.flatnonzero(ro.saw_red):
            L = ro.lengths[k]
            ax.plot(
                np.arange(L + 1) * env.config.dt_s,
                env.cell[ro.states[k, : L + 1]] * env.config.step_m,
                color=colour,
                alpha=0.6,
                lw=1,
                label=name if shown == 0 else None,
            )
            shown += 1
            if shown == 4:
                break
    ax.axhline(env.config.light_m, color="r", ls="--", lw=1, label="stop line")
    ax.axhline(
        env.config.light_m - env.config.view_distance_m, color="grey", ls=":", lw=1, label="light comes into view"
    )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.set_title("Runs that met a red light (scenario 1); the two learned agents coincide", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(os.path.join(outdir, "intersection_trajectories.png"), dpi=120)
    plt.close(fig)

    # 3. Scenario 2 metrics, thesis variant.
    scen = results["thesis"]["scenarios"]
    table = scen[2] if 2 in scen else scen["2"]  # int keys in memory, str keys from JSON
    names = list(table)
    fig, axes = plt.subplots(1, 3, figsize=(9, 3.2))
    for ax, key, label in zip(
        axes,
        ("red_light_violation_rate", "mean_arrival_time_s", "mean_stops"),
        ("red-light violation rate", "mean arrival time (s)", "stops per run"),
    ):
        vals = [table[n][key] for n in names]
        ax.barh(range(len(names)), vals, color=["k"] + ["C0"] * (len(names) - 1))
        for i, v in enumerate(vals):
            ax.text(v, i, f" {v:.3f}" if key.endswith("rate") else f" {v:.2f}", va="center", fontsize=6)
        ax.set_yticks(range(len(names)), names if ax is axes[0] else [""] * len(names), fontsize=7)
        ax.set_title(label, fontsize=8)
        ax.set_xlim(0, max(max(vals) * 1.35, 0.1 if key.endswith("rate") else 1))
        ax.invert_yaxis()
    fig.suptitle("Scenario 2 (unseen intersection), 1000 runs per agent", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(outdir, "intersection_scenario2.png"), dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=1000, help="simulated runs per agent and scenario")
    p.add_argument("--horizon", type=int, default=400, help="horizon (decisions)")
    p.add_argument("--steps", type=int, default=300, help="Adam steps per start")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of " + ", ".join(VARIANTS))
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "out", "intersection.json"), help="JSON output")
    p.add_argument("--img", default=os.path.join(ROOT, "docs", "img"), help="folder for the PNGs")
    p.add_argument("--no-timing", action="store_true", help="skip the fit timing")
    p.add_argument("--plots-only", action="store_true", help="redraw the PNGs from the JSON of an earlier run")
    args = p.parse_args(argv)
    if args.plots_only:
        with open(args.out) as f:
            plots(json.load(f), args.img)
        print(f"figures: {args.img}/intersection_*.png")
        return 0

    from maxent_jax.experiments import intersection as exp

    results = {}
    for name in args.variants.split(","):
        t0 = time.perf_counter()
        results[name] = exp.run(horizon=args.horizon, steps=args.steps, num_runs=args.runs, **VARIANTS[name])
        print(f"\n##### variant {name} ({time.perf_counter() - t0:.0f} s)")
        print(exp.format_result(results[name]), flush=True)
    if not args.no_timing:
        timing = fit_timing(args.horizon, args.steps)
        results["timing"] = timing
        print("\nfit timing (scenario 1, 199 demos, horizon %d, %d Adam steps):" % (args.horizon, args.steps))
        for m, t in timing.items():
            print(
                f"  {m:12s} first call {t['first_s']:.2f} s (compile + run), second {t['second_s']:.2f} s "
                f"({t['per_step_ms']:.1f} ms/step)"
            )
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=1, default=float)
    if all(v in results for v in ("thesis", "several", "red_gap+several")):
        plots(results, args.img)
        print(f"figures: {args.img}/intersection_*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
