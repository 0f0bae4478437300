"""The row primitives of maxent_jax/_push.py (the sparse planes' gather, scatter-add and forward
step, with batch-last batching rules) against the plain jnp operations they replace, under jit,
grad, jvp, hessian and vmap (shared and batched indices), in float64 at 1e-12."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _push as P

S, A, B, M = 7, 3, 2, 4
RNG = np.random.default_rng(0)
SUCC = jnp.asarray(RNG.integers(0, S, size=(B, A, S)))
# NumPy here; the test makes float64 arrays of them under its x64 fixture
_PROB = RNG.dirichlet(np.ones(B), size=(A, S)).transpose(2, 0, 1)
_X = RNG.random((A, S))
_V = RNG.normal(size=S)


def _close(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)


def _pair(v, x, prob, use_primitives):
    """A scalar through all three operations: gather rows, push forward, scatter rows."""
    take = P.take_rows if use_primitives else P.plain_take
    push = P.push_rows if use_primitives else P.plain_push
    add = P.add_rows if use_primitives else (lambda a, i, n: P.plain_add(a, i, num_rows=n))
    g = take(v, SUCC[0])                         # [A, S]
    d = push(x * jnp.tanh(g), prob, SUCC)        # [S]
    e = add(jnp.sin(x) * d[SUCC[1]], SUCC[1], S)  # [S]
    return jnp.sum(jnp.cos(d) * e) + jnp.sum(v * d)


def test_primitives_equal_the_plain_operations_under_every_transformation(x64):
    global PROB
    PROB = jnp.asarray(_PROB)
    X, V_ = jnp.asarray(_X), jnp.asarray(_V)
    f = lambda *a: _pair(*a, True)  # noqa: E731
    ref = lambda *a: _pair(*a, False)  # noqa: E731
    args = (V_, X, PROB)
    _close(jax.jit(f)(*args), ref(*args))
    _close(jax.grad(f, argnums=(0, 1, 2))(*args), jax.grad(ref, argnums=(0, 1, 2))(*args))
    t = tuple(jnp.asarray(RNG.normal(size=a.shape)) for a in args)
    _close(jax.jvp(f, args, t), jax.jvp(ref, args, t))
    _close(jax.hessian(f, argnums=(0, 1, 2))(*args), jax.hessian(ref, argnums=(0, 1, 2))(*args))
    _close(jax.jacrev(jax.grad(f, argnums=1), argnums=2)(*args),
           jax.jacrev(jax.grad(ref, argnums=1), argnums=2)(*args))
    # vmap over the arrays (the batch-last rules), over the MDP's probabilities (the fallback),
    # and grad / hessian under vmap
    vs = jnp.asarray(RNG.normal(size=(M, S)))
    xs = jnp.asarray(RNG.random((M, A, S)))
    ps = jnp.stack([PROB * (1 + 0.1 * i) for i in range(M)])
    for in_axes, batch in (((0, 0, None), (vs, xs, PROB)), ((None, None, 0), (V_, X, ps)), ((0, 0, 0), (vs, xs, ps))):
        _close(jax.vmap(f, in_axes=in_axes)(*batch), jnp.stack([ref(*(b[i] if ax == 0 else b for b, ax in zip(batch, in_axes))) for i in range(M)]))
        _close(jax.vmap(jax.grad(f, argnums=(0, 1)), in_axes=in_axes)(*batch),
               jax.vmap(jax.grad(ref, argnums=(0, 1)), in_axes=in_axes)(*batch))
    # vmap of a Hessian with shared indices (the batch-last rules under second order)
    _close(jax.vmap(jax.hessian(f, argnums=1), in_axes=(0, 0, None))(vs, xs, PROB),
           jax.vmap(jax.hessian(ref, argnums=1), in_axes=(0, 0, None))(vs, xs, PROB))
    # grad of a vmapped sum (vmap inside, transposition of the batch-last forms)
    _close(jax.grad(lambda v, x: jnp.sum(jax.vmap(f, in_axes=(0, 0, None))(v, x, PROB)), argnums=(0, 1))(vs, xs),
           jax.grad(lambda v, x: jnp.sum(jax.vmap(ref, in_axes=(0, 0, None))(v, x, PROB)), argnums=(0, 1))(vs, xs))
