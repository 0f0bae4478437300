"""The optimiser of the route models' costs (``fit_maxent``, ``fit_action``): scipy's L-BFGS-B or
optax Adam on a host-side objective.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from maxent_jax._validation import float_dtype


def minimize(value_and_grad, theta0, *, optimizer: str, steps: int, learning_rate: float, l2: float, progress=None):
    """Minimise ``-objective + l2/2 |theta|^2``; value_and_grad(theta) -> (objective, grad).

    ``optimizer="lbfgs"``: scipy's L-BFGS-B (at most ``steps`` iterations), "adam": optax Adam.
    Returns (theta, objective per evaluation, gradient norm per evaluation).
    """
    vals, norms = [], []
    dtype = float_dtype()

    def loss(th):
        val, g = value_and_grad(jnp.asarray(th, dtype))
        val, g = float(val), np.asarray(g, np.float64)
        th = np.asarray(th, np.float64)
        grad = -g + l2 * th
        vals.append(val)
        norms.append(float(np.linalg.norm(grad)))
        if progress is not None:
            progress(len(vals) - 1, val)
        return -val + 0.5 * l2 * float(th @ th), grad

    if optimizer == "lbfgs":
        from scipy.optimize import minimize as scipy_minimize

        out = scipy_minimize(
            loss, np.asarray(theta0, np.float64), jac=True, method="L-BFGS-B", options={"maxiter": steps, "gtol": 1e-6}
        )
        theta = out.x
    elif optimizer == "adam":
        import optax

        opt = optax.adam(learning_rate)
        theta = jnp.asarray(theta0, dtype)
        state = opt.init(theta)
        for _ in range(steps):
            _, grad = loss(np.asarray(theta))
            updates, state = opt.update(jnp.asarray(grad, dtype), state, theta)
            theta = optax.apply_updates(theta, updates)
    else:
        raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
    return np.asarray(theta, dtype), np.array(vals), np.array(norms)
