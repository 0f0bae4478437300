"""The child process of the kernels' smoke test (``maxent_jax._kernels._smoke_env``): runs a fresh
library once against XLA's results. A module of its own because it imports the package, which
``maxent_jax._kernels`` itself must not (the package imports it)."""

from __future__ import annotations

import json
import os
import sys

from maxent_jax._kernels import TARGETS, targets


def main() -> None:
    """The child of ``maxent_jax._kernels._smoke``: public calls that reach each kernel (``soft_value_iteration``,
    the gradient of ``log_likelihood`` and its JVP, ``state_visitation``) on a small per-action sparse MDP, in
    float32 and float64, with the kernels on and off; exits non-zero where they differ. Prints
    (JSON, last line) the kernels the programs called. It took 11.5 s of CPU (the child's rusage)
    on this project's 2-core AMD EPYC, ~3.5 s of it importing jax, most of the rest compiling
    the four programs."""
    import numpy as np

    import jax
    import maxent_jax as mj
    from maxent_jax.mdp import PER_ACTION_MIN_ELEMENTS

    if targets() is None:
        sys.exit("the library did not load (the warning above says why)")
    A, B, H = 2, 2, 1  # the smallest per-action MDP: S·A = PER_ACTION_MIN_ELEMENTS
    S = -(-PER_ACTION_MIN_ELEMENTS // A)
    rng = np.random.default_rng(0)
    succ = rng.integers(0, S, size=(S, A, B)).astype(np.int32)
    prob = rng.dirichlet(np.ones(B), size=(S, A))
    actions = rng.integers(0, A, size=(2, H))
    states = np.zeros((2, H + 1), np.int64)
    states[:, 0] = rng.integers(0, S, size=2)
    for t in range(H):
        states[:, t + 1] = succ[states[:, t], actions[:, t], 0]
    demos = mj.Demonstrations(states, actions)
    reward = rng.normal(size=S)
    used = set()

    def run(x64):
        with jax.enable_x64(x64):
            mdp = mj.SparseMDP(succ, prob, np.full(S, 1.0 / S))

            def f(r):
                policy = mj.soft_value_iteration(mdp, r, horizon=H).policy
                grad = jax.grad(lambda r: mj.log_likelihood(mdp, r, demos, horizon=H, checkpoint_every=None))
                hvp = jax.jvp(grad, (r,), (jax.numpy.cos(r),))[1]  # forward over reverse: the tangent kernel
                return policy, grad(r), mj.state_visitation(mdp, policy), hvp

            lowered = jax.jit(f).lower(jax.numpy.asarray(reward))
            text = lowered.as_text()
            used.update(t for t in TARGETS.values() if t in text)
            return [np.asarray(x) for x in lowered.compile()(jax.numpy.asarray(reward))]

    native = {x64: run(x64) for x64 in (False, True)}
    os.environ["MAXENT_JAX_NATIVE"] = "0"
    jax.clear_caches()
    for x64 in (False, True):
        for name, a, b in zip(("policy", "gradient", "visitation", "Hessian-vector product"), native[x64], run(x64)):
            # float64: the same arithmetic to rounding; float32: the kernels' exp and log are
            # polynomials (relative error < 2e-8), a few roundings over one step.
            tol = dict(rtol=1e-9, atol=1e-12) if x64 else dict(rtol=1e-4, atol=1e-6)
            if a.shape != b.shape or not np.allclose(a, b, **tol):
                sys.exit(
                    f"{name} ({'float64' if x64 else 'float32'}) differs from XLA's: max |diff| "
                    f"{np.max(np.abs(a - b)) if a.shape == b.shape else (a.shape, b.shape)}"
                )
    print(json.dumps(sorted(used)))
