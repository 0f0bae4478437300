"""The engine under XLA's own compiler settings, the code a user's process runs.

The suite compiles with cheaper settings than a user gets (tests/conftest.py: LLVM level 0,
XLA:CPU's older loop emitters, unsplit code generation, chosen for compile time). This test runs a
few core computations in a fresh process whose XLA_FLAGS carry none of these settings (XLA's
defaults: level 3, fusion emitters, split code generation), in float64 and in float32, and
compares them with the same computations compiled here:

* float64 there vs float64 here: two builds of one computation, equal to 1e-10;
* float32 there (the default dtype) vs float64 here: the float32 tolerance below.

The computations: the log-likelihood and its gradient, and a weighted state visitation, on a
stochastic dense MDP with a masked action; the
goal-conditioned log-likelihood (``Demonstrations(goals=)``, ``boundary="goal"``) and its gradient
on a sparse MDP; ten Adam steps of ``fit``. (Few and small: under XLA's defaults each program
compiles ~2.5x slower than under the suite's settings.)
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import maxent_jax as mj
from conftest import XLA_TEST_FLAGS

TESTS = pathlib.Path(__file__).resolve().parent
S, A, K, T = 10, 3, 3, 8
THETA = np.array([0.6, -0.4, 0.9])


def _dense_problem():
    rng = np.random.default_rng(7)
    P = rng.dirichlet(np.ones(S), size=(S, A))  # [S, A, S], every successor possible
    mask = np.ones((S, A), bool)
    mask[2, 1] = mask[6, 0] = False
    P = np.where(mask[..., None], P, 0.0)
    features = rng.normal(size=(S, K))
    states, actions = [], []
    for _ in range(6):  # walks under the uniform policy over the valid actions
        s, ss, aa = int(rng.integers(S)), [], []
        for _ in range(T):
            a = int(rng.choice(np.flatnonzero(mask[s])))
            ss.append(s)
            aa.append(a)
            s = int(rng.choice(S, p=P[s, a]))
        states.append(ss + [s])
        actions.append(aa)
    mdp = mj.TabularMDP(jnp.asarray(P), jnp.full(S, 1.0 / S), action_mask=mask, features=jnp.asarray(features))
    return mdp, mj.Demonstrations(states, actions)


def _goal_problem():
    """A ring (action 0: s -> s + 1, action 1: s -> s + 2, action 2: a random jump), walks along
    it to each trajectory's own goal."""
    rng = np.random.default_rng(8)
    succ = np.stack([(np.arange(S) + 1) % S, (np.arange(S) + 2) % S, rng.integers(0, S, S)], -1)
    mdp = mj.SparseMDP(
        jnp.asarray(succ[..., None]),
        jnp.ones((S, A, 1)),
        jnp.full(S, 1.0 / S),
        features=jnp.asarray(-np.abs(rng.normal(size=(S, A, K))) - 0.1),
    )
    states, actions, goals = [], [], []
    for start, goal in [(0, 3), (2, 6), (5, 1), (7, 9), (4, 7)]:
        s, ss, aa = start, [start], []
        while s != goal:
            a = 1 if (goal - s) % S >= 2 else 0
            s = int(succ[s, a])
            ss.append(s)
            aa.append(a)
        states.append(ss)
        actions.append(aa)
        goals.append(goal)
    return mdp, mj.Demonstrations(states, actions, goals=goals)


def compute() -> dict:
    """Every compared quantity, in the current default float dtype, as nested lists."""
    dense, demos = _dense_problem()
    sparse, goal_demos = _goal_problem()
    theta = jnp.asarray(THETA, dense.features.dtype)
    w = jnp.asarray(np.random.default_rng(9).normal(size=(T + 1, S)), theta.dtype)

    def ll_dense(th):
        return mj.log_likelihood(dense, dense.features @ th, demos, horizon=T, discount=0.95)

    def visit(th):
        policy = mj.soft_value_iteration(dense, dense.features @ th, horizon=T).policy
        return jnp.sum(w * mj.state_visitation(dense, policy))

    def ll_goals(th):
        return mj.log_likelihood(sparse, sparse.features @ th, goal_demos, horizon=T - 2, boundary="goal")

    @jax.jit
    def everything(th):
        ll, grad = jax.value_and_grad(ll_dense)(th)
        ll_g, grad_g = jax.value_and_grad(ll_goals)(th)
        return dict(ll=ll, grad=grad, visit=visit(th), ll_goals=ll_g, grad_goals=grad_g)

    out = everything(theta)
    out["fit"] = mj.fit(dense, demos, horizon=T, steps=10, learning_rate=0.05).params
    return {k: np.asarray(v, np.float64).tolist() for k, v in out.items()}


WORKER = f"""
import json, sys
sys.path.insert(0, {str(TESTS)!r})
import jax
import test_default_compiler as t
with jax.enable_x64(True):
    f64 = t.compute()
print(json.dumps(dict(f64=f64, f32=t.compute())))
"""


def test_default_compiler_settings_give_the_suites_values(x64):
    env = dict(os.environ)
    # without the suite's XLA flags (tests/conftest.py) and level
    names = ["--xla_backend_optimization_level", *XLA_TEST_FLAGS]
    flags = re.sub("|".join(re.escape(n) + r"=\S+" for n in names), "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = " ".join(flags.split())
    env["JAX_PLATFORMS"] = env.get("JAX_PLATFORMS", "cpu")
    env.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)  # the suite's own setting (tests/conftest.py)
    proc = subprocess.run(
        [sys.executable, "-c", WORKER], capture_output=True, text=True, env=env, timeout=300, cwd=TESTS.parent
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    there = json.loads(proc.stdout.strip().splitlines()[-1])
    here = compute()
    assert set(here) == set(there["f64"]) == set(there["f32"])
    for name, ref in here.items():
        ref = np.asarray(ref)
        assert np.all(np.isfinite(ref)), name
        np.testing.assert_allclose(
            there["f64"][name],
            ref,
            rtol=1e-10,
            atol=1e-12,
            err_msg=f"{name}: float64, default XLA settings vs the suite's",
        )
        # float32 against float64: each of the T = 8 backups rounds its logsumexp and expectations
        # at a few ulps (eps = 1.2e-7) of |V| <= ~10, the errors add over the steps and over the
        # ~50 demonstrated steps a likelihood sums, so ~1e-5 relative to each quantity's scale;
        # 1e-4 of the largest entry leaves 10x room, and a wrong kernel is off by far more.
        scale = max(1.0, float(np.max(np.abs(ref))))
        np.testing.assert_allclose(
            there["f32"][name],
            ref,
            rtol=0,
            atol=1e-4 * scale,
            err_msg=f"{name}: float32 under default XLA settings vs float64",
        )
