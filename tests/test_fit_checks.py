"""What ``fit`` and ``sweep`` check and report: options checked eagerly as ``sweep`` checks them,
non-finite fits reported as NaN (never as a plausible number), the progress bar's compile chunk,
``standard_errors`` away from an optimum, and ``routing.network.from_records``' missing keys."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from maxent_jax.sweep import sweep

T = 4


@pytest.mark.parametrize("lr", [-0.05, 0.0, float("nan"), float("inf"), [0.1, -0.1]])
def test_fit_rejects_a_learning_rate_that_is_not_positive_and_finite(problem, lr):
    mdp, demos = problem
    with pytest.raises(ValueError, match="fit: learning_rate must be finite and > 0"):
        mj.fit(mdp, demos, horizon=T, steps=2, learning_rate=lr)


@pytest.mark.parametrize("steps", [0, -3, 2.5, True, "10", np.float64(3)])
def test_fit_rejects_steps_that_are_not_a_positive_integer(problem, steps):
    mdp, demos = problem
    with pytest.raises(ValueError, match="fit: steps must be a positive int"):
        mj.fit(mdp, demos, horizon=T, steps=steps)


@pytest.mark.parametrize("optimizer", ["sgd", "Adam", object(), optax.adam])
def test_fit_rejects_an_optimizer_it_cannot_run(problem, optimizer):
    mdp, demos = problem
    with pytest.raises(ValueError, match=r"fit: optimizer must be an optax GradientTransformation"):
        mj.fit(mdp, demos, horizon=T, steps=2, optimizer=optimizer)


def test_fit_takes_numpy_steps_and_optimizer_names(problem):
    mdp, demos = problem
    ref = mj.fit(mdp, demos, horizon=T, steps=4, learning_rate=0.1)
    by_name = mj.fit(mdp, demos, horizon=T, steps=np.int64(4), learning_rate=0.1, optimizer="adam")
    assert by_name.history.loss.shape == (4,)
    np.testing.assert_array_equal(np.asarray(by_name.params), np.asarray(ref.params))
    lbfgs = mj.fit(mdp, demos, horizon=T, steps=np.int32(4), optimizer="lbfgs")
    same = mj.fit(mdp, demos, horizon=T, steps=4, optimizer=optax.lbfgs())
    np.testing.assert_array_equal(np.asarray(lbfgs.params), np.asarray(same.params))
    assert float(lbfgs.history.loss[-1]) < float(ref.history.loss[-1])  # L-BFGS, not Adam


def test_a_diverged_sweep_point_reports_nan_not_a_likelihood(problem):
    mdp, demos = problem
    res = sweep(mdp, demos, horizon=T, steps=4, optimizer=optax.sgd(1e38), eval_demos=demos)
    (row,) = res.rows
    assert row["finite"] is False
    assert np.isnan(row["train_log_likelihood"]) and np.isnan(row["eval_log_likelihood"])
    assert "learning_rate" not in row and "learning_rate" not in res.grid  # optimizer= has its own
    ok = sweep(mdp, demos, horizon=T, steps=4, learning_rate=[0.05, 0.1])
    assert [r["learning_rate"] for r in ok.rows] == [0.05, 0.1]
    assert all(r["finite"] and np.isfinite(r["train_log_likelihood"]) for r in ok.rows)


def test_fit_under_jit_reports_a_non_finite_reward_and_a_diverged_restart(problem):
    mdp, demos = problem
    feats = np.array(mdp.features, np.float32)
    feats[4, 4] = np.nan  # one feature entry

    hist = jax.jit(lambda f: mj.fit(mdp.replace(features=f), demos, horizon=T, steps=3).history)(jnp.asarray(feats))
    assert not np.any(np.asarray(hist.finite)) and np.all(np.isnan(np.asarray(hist.loss)))
    # restarts: a start that went non-finite has no final objective to be chosen for
    res = jax.jit(lambda m: mj.fit(m, demos, horizon=T, steps=4, restarts=2, optimizer=optax.sgd(1e38)).restarts)(mdp)
    assert not np.any(np.asarray(res.history.finite).all(axis=-1))
    assert np.all(np.isnan(np.asarray(res.loss))) and np.all(np.isnan(np.asarray(res.log_likelihood)))


def test_progress_bar_says_compiling_until_the_first_chunk_has_run(problem, capsys):
    pytest.importorskip("tqdm")
    mdp, demos = problem
    mj.fit(mdp, demos, horizon=T, steps=4, progress=True)
    err = capsys.readouterr().err
    assert "compiling…" in err and "4/4" in err
    sweep(mdp, demos, horizon=T, steps=4, progress=True, learning_rate=[0.05, 0.1])
    err = capsys.readouterr().err
    assert "compiling…" in err and "4/4" in err


def test_chunk_done_times_only_the_chunks_after_the_first():
    pytest.importorskip("tqdm")
    from maxent_jax._fit_loop import chunk_done as _chunk_done, progress_bar as _progress_bar

    bar = _progress_bar(10, "fit")
    clock = [100.0]
    bar._time = lambda: clock[0]
    bar.start_t = bar.last_print_t = clock[0]
    clock[0] += 50.0  # the compiling chunk: 50 s for 2 steps
    _chunk_done(bar, 0, 2)
    clock[0] += 1.0  # then 2 steps a second
    _chunk_done(bar, 1, 2)
    fmt = bar.format_dict
    rate = (fmt["n"] - fmt["initial"]) / fmt["elapsed"]
    bar.close()
    assert rate == pytest.approx(2.0)


def test_standard_errors_warn_away_from_the_optimum(x64):
    from conftest import random_dense

    rng = np.random.default_rng(0)
    mdp = mj.TabularMDP(**random_dense(rng, 4, 2, num_features=2))
    pol = mj.soft_value_iteration(mdp, mdp.features @ jnp.array([1.0, -0.7]), horizon=3).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=40)
    at = mj.fit(mdp, demos, horizon=3, steps=30, optimizer=optax.lbfgs()).params
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        se = mj.standard_errors(mdp, demos, at, horizon=3)
    off = at + 2.0 * se  # two standard errors from the maximum
    with pytest.warns(UserWarning, match=r"not a maximum .* gradient has norm .* standard errors"):
        mj.standard_errors(mdp, demos, off, horizon=3)


def test_from_records_names_the_segment_and_the_missing_key():
    from maxent_jax.routing.network import from_records

    segs = [
        dict(id="a", length=100.0, speed=10.0, start=(0, 0), end=(100, 0)),
        dict(id="b", length=100.0, speed=10.0, start=(100, 0)),
    ]
    with pytest.raises(ValueError, match=r"segment 'b' lacks 'end'"):
        from_records(segs, [{"from": "a", "to": "b"}])
    segs[1]["end"] = (200, 0)
    with pytest.raises(ValueError, match=r"transition 0 .* lacks 'to'"):
        from_records(segs, [{"from": "a"}])
    net = from_records(segs, [{"from": "a", "to": "b"}])
    assert len(net.segment_ids) == 2
