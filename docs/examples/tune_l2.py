"""Tune ``l2`` by gradient ascent on a held-out log-likelihood, differentiating through ``fit``,
and compare with ``sweep``'s grid on the same fits (see docs/hyperparameters.md).

    PYTHONPATH=. python3 docs/examples/tune_l2.py
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

jax.config.update("jax_enable_x64", True)

import maxent_jax as mj  # noqa: E402
from maxent_jax.sweep import sweep  # noqa: E402

# A random stochastic MDP with K = 8 state features of which 2 matter, and few training
# trajectories: a fit without a penalty overfits the six irrelevant weights.
S, A, K, T = 12, 3, 8, 8
rng = np.random.default_rng(0)
mdp = mj.TabularMDP(rng.dirichlet(np.full(S, 0.3), size=(S, A)), np.full(S, 1 / S),
                    features=rng.normal(size=(S, K)))
theta = np.zeros(K)
theta[:2] = [1.0, -1.0]
expert = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T).policy
train, valid, test = (mj.sample_demonstrations(jax.random.PRNGKey(i), mdp, expert, num_trajectories=n)
                      for i, n in enumerate((20, 200, 2000)))
FIT = dict(horizon=T, learning_rate=0.1, steps=150)  # Adam, fit's default optimizer


def fitted(l2):
    return mj.fit(mdp, train, l2=l2, **FIT).reward


def valid_ll(log_l2):  # l2 = exp(log_l2) keeps it positive
    return mj.log_likelihood(mdp, fitted(jnp.exp(log_l2)), valid, horizon=T)


# Outer loop: Adam on log l2, the gradient through the 150 unrolled steps of the inner fit.
value_and_grad = jax.jit(jax.value_and_grad(valid_ll))
log_l2 = jnp.log(1e-3)
outer = optax.adam(0.5)
state = outer.init(log_l2)
t0 = time.perf_counter()
for i in range(25):
    v, g = value_and_grad(log_l2)
    if i % 4 == 0 or i == 24:
        print(f"step {i:2d}  l2 {float(jnp.exp(log_l2)):.4g}  valid LL {float(v):.5f}  "
              f"d LL / d log l2 {float(g):+.3g}")
    updates, state = outer.update(-g, state)  # ascent
    log_l2 = optax.apply_updates(log_l2, updates)
l2_grad = float(jnp.exp(log_l2))
print(f"gradient-tuned l2 = {l2_grad:.4g} ({time.perf_counter() - t0:.1f} s, compilation included)")
# Forward mode gives the same derivative of one scalar hyperparameter without storing the
# 150 steps (memory independent of the number of steps):
_, d_fwd = jax.jit(lambda x: jax.jvp(valid_ll, (x,), (jnp.ones(()),)))(jnp.log(1e-3))
print(f"jvp at l2 = 0.001: d LL / d log l2 {float(d_fwd):+.3g}")

# The grid: the same fits, one compiled vmap.
t0 = time.perf_counter()
res = sweep(mdp, train, l2=[0.0, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0], eval_demos=valid, **FIT)
print(f"sweep over {len(res.rows)} values of l2 ({time.perf_counter() - t0:.1f} s, compilation included):")
for row in res.rows:
    print(f"  l2 {row['l2']:<6g} valid LL {row['eval_log_likelihood']:.5f}")
best = res.best("eval_log_likelihood", mode="max")
print(f"grid's best l2 = {best['l2']:g}")
for name, l2 in (("no penalty", 0.0), ("grid's best", best["l2"]), ("gradient-tuned", l2_grad)):
    print(f"test LL ({name}, l2 {l2:.4g}): "
          f"{float(mj.log_likelihood(mdp, fitted(l2), test, horizon=T)):.5f}")
