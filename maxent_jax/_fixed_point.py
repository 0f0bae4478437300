"""Fixed-point iteration of a contraction, with an error bound, and the linear solve that
differentiates its fixed point implicitly (``lax.custom_root``): what the infinite-horizon
planners and the discounted occupancies share.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


# Below this many ulps of |x| a step is rounding noise: the iteration cannot get closer, so it
# stops there instead of running to max_iterations (float32; float64 reaches tol long before).
_ROUNDING_ULPS = 1


def _norm(x: Array, norm: str) -> Array:
    """Max-norm or 1-norm of ``x``, ignoring impossible entries (|x| >= 1e29, i.e. ``NEG``)."""
    x = jnp.where(jnp.abs(x) < 1e29, x, 0.0)
    return jnp.max(jnp.abs(x)) if norm == "inf" else jnp.sum(jnp.abs(x))


def fixed_point_iterate(step, x0, discount, tol, max_iterations, norm: str = "inf"):
    """Iterate ``x <- step(x)`` for a ``step`` that contracts by ``discount`` in ``norm``.

    Banach: after a step of size δ = |x_{k+1} - x_k|, |x_{k+1} - x*| <= γ/(1 - γ)·δ. The loop
    stops as soon as that bound is <= ``tol`` (so ``tol`` bounds the error of what is returned),
    or when δ is down to rounding noise (``_ROUNDING_ULPS`` ulps of |x|: the dtype's floor, reached
    in float32 before a small ``tol``), or after ``max_iterations``.

    Args:
      step: ``[n] -> [n]``.
      discount: γ (array, may be traced).
      norm: ``"inf"`` (values: the Bellman operator contracts in the max-norm) or ``"one"``
        (occupancies: d -> d0 + γ P_πᵀ d contracts in the 1-norm).

    Returns:
      ``(x, converged)``, ``converged`` False when ``max_iterations`` stopped it.

    Why not optimistix / lineax: ``optimistix.FixedPointIteration`` stops on the step size
    (|Δy| <= atol + rtol·|y|), the rule that leaves V off by 7.7e-2 at γ = 0.99 (tests/test_planning.py); we would
    still have to derive atol = tol·(1-γ)/γ here, and its implicit adjoint is the same
    custom_root-style linear solve we do with the same contraction. A Newton step (lineax) needs
    the [S, S] Jacobian or a Krylov solve, which does not scale to ``SparseMDP`` graphs of 10^5
    states the way this matrix-free iteration does. Neither package is installed with the project,
    and they would bring equinox, lineax and jaxtyping along.
    """
    eps = jnp.finfo(x0.dtype).eps
    gamma = jnp.asarray(discount, x0.dtype)
    # γ/(1-γ) >= 0; a traced γ = 1 (checked eagerly) would make it inf: then only the
    # rounding floor or max_iterations stop the loop.
    factor = gamma / (1.0 - gamma)

    def cond(c):
        k, _, done = c
        return (~done) & (k < max_iterations)

    def body(c):
        k, x, _ = c
        x_new = step(x)
        delta = _norm(x_new - x, norm)
        floor = _ROUNDING_ULPS * eps * (1.0 + _norm(x_new, norm))
        return k + 1, x_new, (factor * delta <= tol) | (delta <= floor)

    init = (jnp.array(0), x0, jnp.array(False))
    _, x, done = jax.lax.while_loop(cond, body, init)
    return x, done


def float_flag(out):
    """``(x, flag)`` with the flag as a float: ``custom_root(has_aux=True)`` gives a bool aux a
    bool tangent, which its JVP rule rejects (JAX 0.10); callers test ``flag > 0``."""
    x, flag = out
    return x, flag.astype(x.dtype)


def linear_fixed_point_solver(discount, tol, max_iterations, norm: str = "inf"):
    """``tangent_solve`` for ``lax.custom_root`` on a residual f(x) = F(x) - x with F a
    ``discount``-contraction in ``norm``.

    Solves g(x) = (J - I) x = y by iterating x <- J x - y (|J| <= γ in ``norm``, |Jᵀ| <= γ in the
    dual norm), with the same error bound as :func:`fixed_point_iterate`, and wraps it in
    ``lax.custom_linear_solve`` so reverse mode solves the transposed system the same way instead
    of differentiating through a ``while_loop``.
    """
    dual = {"inf": "one", "one": "inf"}[norm]

    def iterate(which):
        def solve(matvec, b):
            return fixed_point_iterate(
                lambda x: matvec(x) + x - b, jnp.zeros_like(b), discount, tol, max_iterations, which
            )[0]

        return solve

    def tangent_solve(g, y):
        return jax.lax.custom_linear_solve(g, y, solve=iterate(norm), transpose_solve=iterate(dual))

    return tangent_solve
