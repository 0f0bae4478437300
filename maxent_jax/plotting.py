"""Plots for IRL results (matplotlib, object-oriented API).

Every function draws on ``ax`` when one is given and otherwise creates a fresh
``matplotlib.figure.Figure`` (not through ``pyplot``, so no GUI backend and no global state is
involved: it works headless, under ``Agg``, in threads and in notebooks, where a returned figure
displays itself). Each returns the ``Axes`` it drew on; ``ax.figure`` is the figure.

* ``plot_reward_grid``      reward ``[S]`` / ``[S, A]`` of a grid world as a heatmap.
* ``plot_visitation_grid``  visitation ``[T + 1, S]`` / ``[S]`` of a grid world as a heatmap.
* ``plot_training_curves``  ``History`` (loss, grad_norm, feature_gap), one or a batch of runs.
* ``plot_routes``           a road graph with per-edge values and highlighted routes.
* ``plot_sweep``            a metric of a hyperparameter sweep against one hyperparameter.
* ``save_figure``           write a figure atomically (temp file + ``os.replace``).

Grid conventions: state ``s`` sits at row ``s // width``, column ``s % width`` (row-major, row 0
at the top), matching ``numpy.reshape(values, (height, width))``.
"""

from __future__ import annotations

import pathlib
from typing import Any, Mapping, Optional, Sequence

import numpy as np

__all__ = [
    "plot_reward_grid",
    "plot_visitation_grid",
    "plot_training_curves",
    "plot_routes",
    "plot_sweep",
    "save_figure",
]


def _matplotlib(module: str):
    """``import matplotlib.<module>``, with the extra to install named where matplotlib is missing."""
    import importlib

    try:
        return importlib.import_module(f"matplotlib.{module}")
    except ImportError as e:
        raise ImportError('maxent_jax.plotting needs matplotlib: pip install "maxent-jax[plot]"') from e


def _new_axes(ax, figsize):
    if ax is not None:
        return ax
    Figure = _matplotlib("figure").Figure

    fig = Figure(figsize=figsize, layout="constrained")
    return fig.add_subplot()


def _as_numpy(x, name: str) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}") from None
    return arr


def _grid_shape(shape, num_states: int, name: str) -> tuple:
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: shape must be (height, width), got {shape!r}") from None
    if h < 1 or w < 1 or h * w != num_states:
        raise ValueError(f"{name}: shape {(h, w)} does not hold {num_states} states (height * width must equal S)")
    return h, w


def _heatmap(ax, grid, *, title, cmap, colorbar, label, vmin=None, vmax=None, annotate=False):
    im = ax.imshow(grid, cmap=cmap, origin="upper", interpolation="nearest", vmin=vmin, vmax=vmax)
    h, w = grid.shape
    ax.set_xticks(range(w)) if w <= 20 else None
    ax.set_yticks(range(h)) if h <= 20 else None
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    if title:
        ax.set_title(title)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, label=label)
    if annotate:
        for (r, c), v in np.ndenumerate(grid):
            ax.text(c, r, f"{v:.2g}", ha="center", va="center", fontsize=7, color="white")
    return im


def plot_reward_grid(
    reward,
    shape,
    *,
    ax=None,
    title: str = "reward",
    cmap: str = "viridis",
    action_reduce: str = "max",
    colorbar: bool = True,
    annotate: bool = False,
    trajectories=None,
    figsize=(4.5, 4),
):
    """Heatmap of a grid world's reward.

    Args:
      reward: ``[S]`` state reward, or ``[S, A]`` state-action reward reduced over actions with
        ``action_reduce`` ("max" or "mean"). Masked actions may carry a large negative value;
        "max" ignores them.
      shape: ``(height, width)`` with ``height * width == S`` (row-major states).
      ax: axes to draw on (a new figure when None).
      title, cmap, colorbar, annotate: display options (annotate writes each cell's value).
      trajectories: optional int ``[N, T + 1]`` state sequences (or a ``Demonstrations``) to draw
        as paths over the map (``-1`` / padding after the end is ignored when lengths are known).

    Returns:
      The ``Axes``; ``ax.images[0].get_array()`` is the ``[height, width]`` grid drawn.
    """
    r = _as_numpy(reward, "plot_reward_grid: reward")
    if r.ndim == 2:
        if action_reduce == "max":
            r = r.max(axis=1)
        elif action_reduce == "mean":
            r = r.mean(axis=1)
        else:
            raise ValueError(f"plot_reward_grid: action_reduce must be 'max' or 'mean', got {action_reduce!r}")
    elif r.ndim != 1:
        raise ValueError(f"plot_reward_grid: reward must be [S] or [S, A], got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("plot_reward_grid: reward has NaN or infinite entries")
    h, w = _grid_shape(shape, r.shape[0], "plot_reward_grid")
    ax = _new_axes(ax, figsize)
    _heatmap(ax, r.reshape(h, w), title=title, cmap=cmap, colorbar=colorbar, label="reward", annotate=annotate)
    if trajectories is not None:
        _draw_grid_paths(ax, trajectories, w, h * w)
    return ax


def _draw_grid_paths(ax, trajectories, width, num_states):
    states = getattr(trajectories, "states", trajectories)
    lengths = getattr(trajectories, "lengths", None)
    states = np.asarray(states)
    if states.ndim != 2:
        raise ValueError(f"trajectories must be [N, T + 1] states, got shape {states.shape}")
    for i, row in enumerate(states):
        n = states.shape[1] if lengths is None else int(np.asarray(lengths)[i]) + 1
        row = row[:n]
        row = row[(row >= 0) & (row < num_states)]
        if row.size == 0:
            continue
        ax.plot(row % width, row // width, "-", color="white", alpha=0.5, lw=1.2)
        ax.plot(row[:1] % width, row[:1] // width, "o", color="white", ms=4)


def plot_visitation_grid(
    visitation,
    shape,
    *,
    ax=None,
    title: str = "state visitation",
    cmap: str = "magma",
    time: Optional[int] = None,
    colorbar: bool = True,
    log: bool = False,
    figsize=(4.5, 4),
):
    """Heatmap of a grid world's state visitation.

    Args:
      visitation: ``[T + 1, S]`` (``state_visitation``) summed over time, unless ``time`` picks one
        row; or ``[S]`` (e.g. a discounted occupancy or demonstration counts).
      shape: ``(height, width)`` with ``height * width == S``.
      time: draw ``visitation[time]`` only.
      log: colour by ``log10(visitation + 1e-12)``.

    Returns:
      The ``Axes``; ``ax.images[0].get_array()`` is the grid drawn.
    """
    d = _as_numpy(visitation, "plot_visitation_grid: visitation")
    if d.ndim == 2:
        if time is not None:
            if not -d.shape[0] <= time < d.shape[0]:
                raise ValueError(f"plot_visitation_grid: time {time} out of range for {d.shape[0]} rows")
            d = d[time]
        else:
            d = d.sum(axis=0)
    elif d.ndim != 1:
        raise ValueError(f"plot_visitation_grid: visitation must be [T + 1, S] or [S], got shape {d.shape}")
    elif time is not None:
        raise ValueError("plot_visitation_grid: time needs a [T + 1, S] visitation")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError("plot_visitation_grid: visitation must be finite and non-negative")
    h, w = _grid_shape(shape, d.shape[0], "plot_visitation_grid")
    grid = d.reshape(h, w)
    if log:
        grid = np.log10(grid + 1e-12)
    ax = _new_axes(ax, figsize)
    _heatmap(
        ax, grid, title=title, cmap=cmap, colorbar=colorbar, label="log10 expected visits" if log else "expected visits"
    )
    return ax


_CURVES = ("loss", "grad_norm", "feature_gap")


def plot_training_curves(
    history,
    *,
    axes=None,
    labels: Optional[Sequence[str]] = None,
    fields: Sequence[str] = _CURVES,
    logy: Sequence[str] = ("grad_norm",),
    figsize=None,
):
    """Training curves of one fit or of a batch of fits (e.g. a sweep).

    Args:
      history: a ``History`` (or any object / mapping with the named fields) whose fields are
        ``[steps]`` for one run or ``[B, steps]`` for B runs (one line per run).
      axes: a sequence of ``len(fields)`` axes (a new figure with one row of panels when None).
      labels: ``B`` legend labels for batched histories.
      fields: which fields to draw, one panel each. Missing (None) fields are skipped.
      logy: fields drawn on a log y-axis.

    Returns:
      The list of ``Axes`` (one per drawn field); each panel's ``ax.lines[i].get_ydata()`` is run
      ``i``'s curve.
    """

    def get(name):
        if isinstance(history, Mapping):
            return history.get(name)
        return getattr(history, name, None)

    series = []
    for name in fields:
        v = get(name)
        if v is None:
            continue
        arr = _as_numpy(v, f"plot_training_curves: {name}")
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2:
            raise ValueError(f"plot_training_curves: {name} must be [steps] or [B, steps], got shape {arr.shape}")
        series.append((name, arr))
    if not series:
        raise ValueError(f"plot_training_curves: history has none of the fields {list(fields)}")
    batch = series[0][1].shape[0]
    for name, arr in series:
        if arr.shape[0] != batch:
            raise ValueError(f"plot_training_curves: {name} has {arr.shape[0]} runs, {series[0][0]} has {batch}")
    if labels is not None and len(labels) != batch:
        raise ValueError(f"plot_training_curves: {len(labels)} labels for {batch} runs")
    if axes is None:
        Figure = _matplotlib("figure").Figure

        fig = Figure(figsize=figsize or (4 * len(series), 3.2), layout="constrained")
        axes = list(np.atleast_1d(fig.subplots(1, len(series))))
    else:
        axes = list(axes)
        if len(axes) < len(series):
            raise ValueError(f"plot_training_curves: need {len(series)} axes, got {len(axes)}")
    for ax, (name, arr) in zip(axes, series):
        steps = np.arange(arr.shape[1])
        for i in range(batch):
            ax.plot(
                steps,
                arr[i],
                lw=1.2,
                alpha=0.9 if batch <= 8 else 0.5,
                label=None if labels is None else str(labels[i]),
            )
        ax.set_xlabel("step")
        ax.set_title(name.replace("_", " "))
        if name in logy and np.all(arr[np.isfinite(arr)] > 0):
            ax.set_yscale("log")
        if labels is not None and batch <= 12:
            ax.legend(fontsize=7)
    return axes[: len(series)]


def plot_routes(
    positions,
    src,
    dst,
    *,
    ax=None,
    edge_values=None,
    routes=None,
    route_labels: Optional[Sequence[str]] = None,
    cmap: str = "coolwarm",
    title: str = "routes",
    colorbar: bool = True,
    node_size: float = 6.0,
    figsize=(6, 5),
):
    """A directed road graph coloured by a per-edge value, with routes drawn on top.

    Args:
      positions: ``[S, 2]`` node coordinates (x, y), e.g. longitude / latitude.
      src, dst: int ``[E]`` edge endpoints (the same edge list given to ``SparseMDP.from_edges``).
      edge_values: optional ``[E]`` value per edge (reward, visitation, ...) mapped to ``cmap``;
        grey edges when None.
      routes: optional sequence of node sequences (each an int array of states); each is drawn as
        a thick polyline.
      route_labels: legend labels for ``routes``.

    Returns:
      The ``Axes``; ``ax.collections[0]`` is the edge ``LineCollection`` (its ``get_array()`` is
      ``edge_values``), and the route polylines are ``ax.lines``.
    """
    LineCollection = _matplotlib("collections").LineCollection

    pos = _as_numpy(positions, "plot_routes: positions")
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"plot_routes: positions must be [S, 2], got shape {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("plot_routes: positions have NaN or infinite entries")
    S = pos.shape[0]
    src, dst = np.asarray(src), np.asarray(dst)
    if src.ndim != 1 or src.shape != dst.shape:
        raise ValueError(f"plot_routes: src and dst must be [E] of one length, got {src.shape} and {dst.shape}")
    if src.size and (src.dtype.kind not in "iu" or dst.dtype.kind not in "iu"):
        raise ValueError("plot_routes: src and dst must be integer node indices")
    if src.size and (src.min() < 0 or dst.min() < 0 or src.max() >= S or dst.max() >= S):
        raise ValueError(f"plot_routes: edge endpoints must lie in [0, {S})")
    ax = _new_axes(ax, figsize)
    segments = np.stack([pos[src], pos[dst]], axis=1) if src.size else np.zeros((0, 2, 2))
    lc = LineCollection(segments, linewidths=1.0, zorder=1)
    if edge_values is not None:
        ev = _as_numpy(edge_values, "plot_routes: edge_values")
        if ev.shape != src.shape:
            raise ValueError(f"plot_routes: edge_values must be [E] = {src.shape}, got {ev.shape}")
        if not np.all(np.isfinite(ev)):
            raise ValueError("plot_routes: edge_values have NaN or infinite entries")
        lc.set_array(ev)
        lc.set_cmap(cmap)
    else:
        lc.set_color("0.6")
    ax.add_collection(lc)
    ax.scatter(pos[:, 0], pos[:, 1], s=node_size, color="0.3", zorder=2)
    if edge_values is not None and colorbar:
        ax.figure.colorbar(lc, ax=ax, label="edge value")
    if routes is not None:
        routes = list(routes)
        if route_labels is not None and len(route_labels) != len(routes):
            raise ValueError(f"plot_routes: {len(route_labels)} labels for {len(routes)} routes")
        for i, route in enumerate(routes):
            r = np.asarray(route)
            if r.ndim != 1 or r.dtype.kind not in "iu" or (r.size and (r.min() < 0 or r.max() >= S)):
                raise ValueError(f"plot_routes: route {i} must be a 1-D sequence of node indices in [0, {S})")
            ax.plot(
                pos[r, 0],
                pos[r, 1],
                "-",
                lw=3,
                alpha=0.8,
                zorder=3,
                label=None if route_labels is None else route_labels[i],
            )
        if route_labels is not None:
            ax.legend(fontsize=8)
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    return ax


def plot_sweep(
    rows,
    *,
    x: str,
    y: str,
    hue: Optional[str] = None,
    ax=None,
    logx: bool = True,
    figsize=(5, 3.5),
    title: Optional[str] = None,
):
    """A sweep metric against one hyperparameter, one line per value of ``hue``.

    Points that share ``x`` and ``hue`` (other hyperparameters, seeds, MDPs) are averaged; the
    shaded band is their min-max range.

    Args:
      rows: the sweep table: a list of dict rows, or a pandas DataFrame.
      x, y: column names (e.g. ``"learning_rate"``, ``"final_loss"``).
      hue: optional column whose values get separate lines (e.g. ``"l2"``).

    Returns:
      The ``Axes``; ``ax.lines[i].get_ydata()`` holds line ``i``'s means.
    """
    if hasattr(rows, "to_dict"):
        rows = rows.to_dict("records")
    rows = list(rows)
    if not rows:
        raise ValueError("plot_sweep: empty sweep table")
    for col in (x, y) + ((hue,) if hue else ()):
        if col not in rows[0]:
            raise ValueError(f"plot_sweep: no column {col!r}; columns are {sorted(rows[0])}")
    ax = _new_axes(ax, figsize)
    groups: dict = {}
    for row in rows:
        groups.setdefault(row[hue] if hue else None, {}).setdefault(float(row[x]), []).append(float(row[y]))
    for key in sorted(groups, key=lambda k: (k is None, k)):
        xs = sorted(groups[key])
        vals = [np.asarray(groups[key][v]) for v in xs]
        mean = np.array([v.mean() for v in vals])
        ax.plot(
            xs,
            mean,
            "o-",
            label=None if hue is None else f"{hue}={key:g}" if isinstance(key, (int, float)) else f"{hue}={key}",
        )
        if any(v.size > 1 for v in vals):
            ax.fill_between(xs, [v.min() for v in vals], [v.max() for v in vals], alpha=0.2)
    if logx and all(float(r[x]) > 0 for r in rows):
        NullFormatter = _matplotlib("ticker").NullFormatter

        ax.set_xscale("log")
        ticks = sorted({float(r[x]) for r in rows})
        if len(ticks) <= 8:
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
            ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if hue:
        ax.legend(fontsize=8)
    ax.set_title(title or f"{y} vs {x}")
    return ax


def save_figure(fig_or_ax: Any, path, *, dpi: int = 120) -> pathlib.Path:
    """Save a figure (or the figure of an ``Axes``) atomically; the format follows the suffix."""
    fig = getattr(fig_or_ax, "figure", fig_or_ax)
    if hasattr(fig_or_ax, "savefig"):
        fig = fig_or_ax
    if not hasattr(fig, "savefig"):
        raise ValueError(f"save_figure: expected a Figure or Axes, got {type(fig_or_ax).__name__}")
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    directory = path.parent if str(path.parent) else pathlib.Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    from maxent_jax.checkpoint import atomic_write

    atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=dpi), durable=False)
    return path
