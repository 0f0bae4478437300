"""Tests for maxent_jax.plotting: the drawn data equals the input, bad input raises ValueError."""

import io

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from maxent_jax import plotting


def _png_bytes(ax):
    buf = io.BytesIO()
    ax.figure.savefig(buf, format="png")
    data = buf.getvalue()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return data


def test_reward_grid_draws_the_row_major_grid():
    rng = np.random.default_rng(0)
    reward = rng.normal(size=12)
    ax = plotting.plot_reward_grid(reward, (3, 4))
    drawn = np.asarray(ax.images[0].get_array())
    assert drawn.shape == (3, 4)
    # state s at row s // 4, column s % 4
    for s in range(12):
        assert drawn[s // 4, s % 4] == pytest.approx(reward[s])
    _png_bytes(ax)


def test_reward_grid_reduces_state_action_rewards():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(6, 3))
    r[2, 1] = -1e9  # a masked action's large negative value
    ax = plotting.plot_reward_grid(r, (2, 3), action_reduce="max")
    np.testing.assert_allclose(ax.images[0].get_array(), r.max(1).reshape(2, 3))
    ax = plotting.plot_reward_grid(r[:, :1], (2, 3), action_reduce="mean", colorbar=False)
    np.testing.assert_allclose(ax.images[0].get_array(), r[:, 0].reshape(2, 3))


def test_reward_grid_overlays_trajectories():
    states = np.array([[0, 1, 2, 5], [3, 4, 4, 4]])
    ax = plotting.plot_reward_grid(np.zeros(6), (2, 3), trajectories=states)
    path = ax.lines[0]
    np.testing.assert_array_equal(path.get_xdata(), states[0] % 3)
    np.testing.assert_array_equal(path.get_ydata(), states[0] // 3)


@pytest.mark.parametrize(
    "reward, shape",
    [
        (np.zeros(12), (3, 5)),  # does not hold 12 states
        (np.zeros((2, 3, 4)), (2, 3)),  # rank 3
        (np.array([0.0, np.nan, 1.0, 2.0]), (2, 2)),  # NaN
        (np.zeros(4), (2,)),  # not (height, width)
        (np.zeros(4), (-2, -2)),  # negative sizes
        (["a", "b"], (1, 2)),  # not numeric
    ],
)
def test_reward_grid_rejects_bad_input(reward, shape):
    with pytest.raises(ValueError):
        plotting.plot_reward_grid(reward, shape)


def test_visitation_grid_sums_over_time_or_picks_a_row():
    rng = np.random.default_rng(2)
    d = rng.dirichlet(np.ones(9), size=5)  # [T + 1, S]
    ax = plotting.plot_visitation_grid(d, (3, 3))
    np.testing.assert_allclose(ax.images[0].get_array(), d.sum(0).reshape(3, 3))
    ax = plotting.plot_visitation_grid(d, (3, 3), time=2, log=True)
    np.testing.assert_allclose(ax.images[0].get_array(), np.log10(d[2] + 1e-12).reshape(3, 3))
    _png_bytes(ax)
    with pytest.raises(ValueError):
        plotting.plot_visitation_grid(d, (3, 3), time=5)
    with pytest.raises(ValueError):
        plotting.plot_visitation_grid(-d, (3, 3))


def test_training_curves_one_and_many_runs():
    hist = {"loss": np.linspace(2, 1, 7), "grad_norm": np.geomspace(1, 1e-3, 7), "feature_gap": None}
    axes = plotting.plot_training_curves(hist)
    assert len(axes) == 2  # feature_gap None is skipped
    np.testing.assert_allclose(axes[0].lines[0].get_ydata(), hist["loss"])
    assert axes[1].get_yscale() == "log"

    batched = {"loss": np.arange(12.0).reshape(3, 4), "grad_norm": np.ones((3, 4)), "feature_gap": np.zeros((3, 4))}
    axes = plotting.plot_training_curves(batched, labels=["a", "b", "c"])
    assert len(axes) == 3 and len(axes[0].lines) == 3
    np.testing.assert_allclose(axes[0].lines[2].get_ydata(), [8, 9, 10, 11])
    _png_bytes(axes[0])
    with pytest.raises(ValueError):
        plotting.plot_training_curves(batched, labels=["a"])
    with pytest.raises(ValueError):
        plotting.plot_training_curves({"loss": np.ones((2, 3)), "grad_norm": np.ones((3, 3))})
    with pytest.raises(ValueError):
        plotting.plot_training_curves({})


def test_routes_colours_edges_and_draws_routes():
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    src = np.array([0, 1, 2, 3, 0])
    dst = np.array([1, 2, 3, 0, 2])
    values = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    ax = plotting.plot_routes(pos, src, dst, edge_values=values, routes=[[0, 1, 2], [0, 2]], route_labels=["a", "b"])
    lc = ax.collections[0]
    np.testing.assert_allclose(lc.get_array(), values)
    segs = lc.get_segments()
    np.testing.assert_allclose(segs[4], [pos[0], pos[2]])
    np.testing.assert_allclose(ax.lines[0].get_xdata(), pos[[0, 1, 2], 0])
    _png_bytes(ax)
    with pytest.raises(ValueError):
        plotting.plot_routes(pos, src, np.array([1, 2, 3, 0, 9]))  # endpoint out of range
    with pytest.raises(ValueError):
        plotting.plot_routes(pos, src, dst, edge_values=values[:3])
    with pytest.raises(ValueError):
        plotting.plot_routes(pos, src, dst, routes=[[0, 7]])
    with pytest.raises(ValueError):
        plotting.plot_routes(pos[:, :1], src, dst)


def test_sweep_plot_averages_groups():
    rows = [
        {"learning_rate": lr, "l2": l2, "seed": seed, "final_loss": lr * 10 + l2 + seed}
        for lr in (0.01, 0.1)
        for l2 in (0.0, 1.0)
        for seed in (0, 1)
    ]
    ax = plotting.plot_sweep(rows, x="learning_rate", y="final_loss", hue="l2")
    assert len(ax.lines) == 2
    # l2 = 0 line: means over seeds 0, 1 -> lr * 10 + 0.5
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [0.6, 1.5])
    np.testing.assert_allclose(ax.lines[1].get_ydata(), [1.6, 2.5])
    assert ax.get_xscale() == "log"
    with pytest.raises(ValueError):
        plotting.plot_sweep(rows, x="nope", y="final_loss")
    with pytest.raises(ValueError):
        plotting.plot_sweep([], x="a", y="b")


def test_save_figure_is_atomic(tmp_path, monkeypatch):
    ax = plotting.plot_reward_grid(np.arange(4.0), (2, 2))
    target = tmp_path / "r.png"
    plotting.save_figure(ax, target)
    good = target.read_bytes()
    assert good[:4] == b"\x89PNG"

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ax.figure, "savefig", boom)
    with pytest.raises(RuntimeError):
        plotting.save_figure(ax.figure, target)
    assert target.read_bytes() == good  # the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["r.png"]  # no temp file left behind
