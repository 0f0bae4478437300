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


def _loop_push(x, prob, succ):
    """The forward step as one scatter-add per successor slot (``plain_push`` does one for all
    slots): the reference, independent of the primitive's implementation."""
    out = jnp.zeros((succ.shape[-1],) + x.shape[2:], x.dtype)
    for b in range(succ.shape[0]):
        out = out.at[succ[b].reshape(-1)].add((P._expand(prob[b], x) * x).reshape((-1,) + x.shape[2:]))
    return out


def _pair(v, x, prob, use_primitives):
    """A scalar through all three operations: gather rows, push forward, scatter rows."""
    take = P.take_rows if use_primitives else P.plain_take
    push = P.push_rows if use_primitives else _loop_push
    add = P.add_rows if use_primitives else (lambda a, i, n: P.plain_add(a, i, num_rows=n))
    g = take(v, SUCC[0])  # [A, S]
    d = push(x * jnp.tanh(g), prob, SUCC)  # [S]
    e = add(jnp.sin(x) * d[SUCC[1]], SUCC[1], S)  # [S]
    return jnp.sum(jnp.cos(d) * e) + jnp.sum(v * d)


def test_primitives_equal_the_plain_operations_under_every_transformation(x64):
    """Each transformation of the primitive path next to the same transformation of the plain
    path. Compiling dominates (eagerly, every op of every derivative compiles on its own), so both
    paths of all the checks are in one jitted program, built per side."""
    X, V_, PROB = jnp.asarray(_X), jnp.asarray(_V), jnp.asarray(_PROB)
    args = (V_, X, PROB)
    t = tuple(jnp.asarray(RNG.normal(size=a.shape)) for a in args)
    vs = jnp.asarray(RNG.normal(size=(M, S)))
    xs = jnp.asarray(RNG.random((M, A, S)))
    ps = jnp.stack([PROB * (1 + 0.1 * i) for i in range(M)])

    def checks(use_primitives, args, t, vs, xs, ps):
        V_, X, PROB = args
        f = lambda *a: _pair(*a, use_primitives)  # noqa: E731
        out = dict(
            value=f(*args),
            grad=jax.grad(f, argnums=(0, 1, 2))(*args),
            jvp=jax.jvp(f, args, t),
            hessian=jax.hessian(f, argnums=(0, 1, 2))(*args),
            jacrev_grad=jax.jacrev(jax.grad(f, argnums=1), argnums=2)(*args),
            # vmap of a Hessian with shared indices (the batch-last rules under second order)
            vmap_hessian=jax.vmap(jax.hessian(f, argnums=1), in_axes=(0, 0, None))(vs, xs, PROB),
            # grad of a vmapped sum (vmap inside, transposition of the batch-last forms)
            grad_of_vmap=jax.grad(lambda v, x: jnp.sum(jax.vmap(f, in_axes=(0, 0, None))(v, x, PROB)), argnums=(0, 1))(
                vs, xs
            ),
        )
        # vmap over the arrays (the batch-last rules), over the MDP's probabilities (the
        # fallback), and grad under vmap; the plain side is a loop of single calls
        for in_axes, batch in (
            ((0, 0, None), (vs, xs, PROB)),
            ((None, None, 0), (V_, X, ps)),
            ((0, 0, 0), (vs, xs, ps)),
        ):
            key = "".join("b" if ax == 0 else "s" for ax in in_axes)
            if use_primitives:
                out["vmap_" + key] = jax.vmap(f, in_axes=in_axes)(*batch)
            else:
                out["vmap_" + key] = jnp.stack(
                    [f(*(b[i] if ax == 0 else b for b, ax in zip(batch, in_axes))) for i in range(M)]
                )
            out["vmap_grad_" + key] = jax.vmap(jax.grad(f, argnums=(0, 1)), in_axes=in_axes)(*batch)
        return out

    _close(_pair(*args, True), _pair(*args, False))  # eagerly too: the primitives' impl rules
    run = jax.jit(checks, static_argnums=0)  # arrays as arguments: no constant folding
    got = run(True, args, t, vs, xs, ps)
    want = run(False, args, t, vs, xs, ps)
    assert sorted(got) == sorted(want)
    for k in want:
        _close(got[k], want[k])


def test_forward_step_lowers_to_the_native_kernel_on_cpu(x64, monkeypatch):
    """On CPU with the kernels on, push_rows of plain planes is one native loop
    (maxent_jax/_kernels): the lowered program has its custom call, and equals the loop of
    scatters; with MAXENT_JAX_NATIVE=0 it is XLA's scatter again."""
    from maxent_jax import _kernels

    x, prob, succ = jnp.asarray(_X), jnp.asarray(_PROB), SUCC.astype(jnp.int32)
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "1")
    native = "custom_call" in jax.jit(lambda x: P.push_rows(x, prob, succ)).lower(x).as_text()
    assert native == (_kernels.compiler() is not None)  # a compiler builds the kernels; none: XLA
    _close(jax.jit(lambda x: P.push_rows(x, prob, succ))(x), _loop_push(x, prob, succ))
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    assert "custom_call" not in jax.jit(lambda x: P.push_rows(x, prob, succ)).lower(x).as_text()


def test_forward_step_in_chunks_on_threads(x64, monkeypatch):
    """B·A·S = 65,536 updates: two chunks on XLA's threads, each into its own [S], added in
    order. Equal to the loop of scatters, and to the last bit to one thread's result."""
    from maxent_jax import _kernels

    rng = np.random.default_rng(3)
    S_, A_, B_ = 512, 8, 16
    succ = jnp.asarray(rng.integers(0, S_, size=(B_, A_, S_)), jnp.int32)
    prob = jnp.asarray(rng.dirichlet(np.ones(B_), size=(A_, S_)).transpose(2, 0, 1))
    x = jnp.asarray(rng.random((A_, S_)))
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "1")
    push = lambda x: P.push_rows(x, prob, succ)  # noqa: E731
    assert ("custom_call" in jax.jit(push).lower(x).as_text()) == (_kernels.compiler() is not None)
    threaded = np.asarray(jax.jit(push)(x))
    _close(threaded, _loop_push(x, prob, succ))
    monkeypatch.setenv("MAXENT_JAX_THREADS", "1")
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda x: P.push_rows(x, prob, succ))(x)), threaded)
