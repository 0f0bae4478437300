"""Figures of the route experiment: a map with a demonstrated and a predicted route,
destination-prediction accuracy against the fraction of the route observed, and RHIP's planning
horizon against accuracy and cost.

Each function writes a PNG file and returns nothing. They draw on a ``matplotlib.figure.Figure``
of their own, without pyplot, so they leave the process's matplotlib backend and its open figures
as they are. matplotlib is the ``plot`` extra (``pip install "maxent-jax[plot]"``), imported when a
function is called.
"""

from __future__ import annotations

import numpy as np

from .network import RoadNetwork

__all__ = ["plot_destination_accuracy", "plot_rhip", "plot_routes"]


def _figure(**kwargs):
    try:
        from matplotlib.figure import Figure
    except ImportError as e:  # pragma: no cover - exercised by tests/test_light_install.py
        raise ImportError('maxent_jax.routing.plot needs matplotlib: pip install "maxent-jax[plot]"') from e
    return Figure(**kwargs)


def _lines(net: RoadNetwork, segments):
    if net.shapes is not None:
        return [net.shapes[s] for s in segments]
    return [np.stack([net.start_xy[s], net.end_xy[s]]) for s in segments]


def plot_routes(net: RoadNetwork, routes: dict, path: str, *, title: str = "") -> None:
    """Draw the network in grey and each ``{label: segment array}`` route on top; save PNG."""
    fig = _figure(figsize=(7, 7))
    ax = fig.subplots()
    from matplotlib.collections import LineCollection

    ax.add_collection(LineCollection(_lines(net, range(net.num_segments)), colors="0.8", linewidths=0.6))
    styles = [
        dict(color="tab:blue", lw=5, alpha=0.6),
        dict(color="tab:red", lw=2, ls="--"),
        dict(color="tab:green", lw=1.5, ls=":"),
    ]
    for (label, route), style in zip(routes.items(), styles):
        lines = _lines(net, route)
        ax.plot([], [], label=label, **style)
        for ln in lines:
            ax.plot(ln[:, 0], ln[:, 1], **style)
    first = next(iter(routes.values()))
    o, g = _lines(net, [first[0]])[0], _lines(net, [first[-1]])[0]
    ax.plot(*o.mean(0), "o", color="k", ms=9, label="origin")
    ax.plot(*g.mean(0), "*", color="k", ms=14, label="destination")
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="best", fontsize=9)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_destination_accuracy(result: dict, path: str, *, title: str = "") -> None:
    """Plot :func:`destination_accuracy` output (accuracy vs fraction observed); save PNG."""
    fig = _figure(figsize=(6, 4))
    ax = fig.subplots()
    x = 100 * np.asarray(result["fractions"])
    ax.plot(x, 100 * np.asarray(result["maxent"]), "o-", label="MaxEnt posterior (top-1)")
    ax.plot(x, 100 * np.asarray(result["mean_true_probability"]), "s--", label="MaxEnt P(true destination)")
    ax.plot(x, 100 * np.asarray(result["prior"]), "k:", label="prior only (top-1)")
    ax.set_xlabel("% of route observed")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_rhip(results: dict, path: str, *, title: str = "") -> None:
    """Match % and CPU time per gradient step against RHIP's planning horizon H, one per map.

    ``results``: ``{map name: rows of experiments.routes.rhip_sweep}``. RHIP rows sit at their
    H; MaxEnt++ (H = inf) at the right end; plain MaxEnt as a dashed level per map.
    """
    finite = sorted({r["H"] for rows in results.values() for r in rows if r["receding"] and r["H"] is not None})
    x_inf = (finite[-1] * 2.5) if finite else 1.0
    fig = _figure(figsize=(11, 4.2))
    ax1, ax2 = fig.subplots(1, 2)
    for k, (name, rows) in enumerate(results.items()):
        color = f"C{k}"
        pts = sorted((r["H"] if r["receding"] else x_inf, r) for r in rows if r["boundary"] == "shortest_path")
        xs = [x for x, _ in pts]
        ax1.plot(xs, [r["match"] for _, r in pts], "o-", color=color, label=name)
        ax2.plot(xs, [1e3 * r["fit_cpu_per_evaluation_s"] for _, r in pts], "o-", color=color, label=name)
        for r in rows:
            if r["boundary"] == "goal":
                ax1.axhline(r["match"], color=color, ls="--", lw=1)
                ax2.axhline(1e3 * r["fit_cpu_per_evaluation_s"], color=color, ls="--", lw=1)
    for ax in (ax1, ax2):
        ax.set_xscale("log")
        ax.set_xticks(finite + [x_inf])
        ax.set_xticklabels([str(h) for h in finite] + ["∞\n(MaxEnt++)"])
        ax.set_xlabel("RHIP planning horizon H")
        ax.grid(alpha=0.3)
    ax2.set_yscale("log")
    ax1.set_ylabel("held-out route match (%)")
    ax2.set_ylabel("gradient step (ms process CPU, mean over the fit)")
    ax1.legend(title="dashed: MaxEnt (boundary='goal')", fontsize=8, title_fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
