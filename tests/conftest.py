"""Shared fixtures: float64 switch, random MDP factories, jit / no-jit parametrisation."""

from __future__ import annotations

import contextlib
import os

# The suite's time is mostly XLA compiling many small programs once each (~75% of a heavy test's
# wall time; jax.monitoring's backend_compile_duration), not running them. Two XLA:CPU options
# cut that without changing what is computed:
# * --xla_cpu_use_fusion_emitters=false: XLA:CPU's older loop emitters instead of its MLIR fusion
#   emitters. Measured (4 compile-heavy tests, serial): 80 s -> 56 s, backend compile 57 s -> 35 s;
#   a 200-step float32 fit at H = 250 runs as fast (0.89 vs 0.94 s), its gradient is bit-identical
#   and its fitted weights differ in the 7th digit (float32 rounding of another loop order).
# * --xla_backend_optimization_level=0 (XLA's default is 3): LLVM does not optimise the emitted
#   kernels. XLA's own HLO passes (fusion, simplification) still run; LLVM's inlining,
#   vectorisation and optimising code generation do not (a perf profile of the heaviest test at
#   level 1: LLVM 31% of the process's samples, XLA's HLO passes 10%, Python 36%).
#   The full suite (pytest -n 2, this project's 2-core AMD machine): 565-579 s at level 1,
#   443 s at level 0 everywhere, every test passing at both. The price: the kernels run up to
#   10x slower (a 150-step highway fit: 1.7 s -> 18 s), so the few tests whose time is running,
#   not compiling, are marked ``llvm_optimized`` and compile at level 1 (see ``llvm_level``).
# The tests compare against references with tolerances derived from the computation, so they hold
# under any of these settings; tests/test_default_compiler.py checks the engine once under XLA's
# own defaults (level 3, fusion emitters), the code a user's process runs. Set before jax creates
# its CPU backend (it reads XLA_FLAGS then); a user's own setting of either flag is kept;
# subprocesses and notebook kernels started by tests inherit os.environ.
# XLA aborts on a flag it does not know, and the fusion-emitter one is recent: it is set only
# for jaxlib >= 0.7 (older builds keep their default emitters). Importing jaxlib.version
# does not start a backend.
from jaxlib.version import __version__ as _jaxlib_version

SUITE_LLVM_LEVEL = 0
_FLAGS = [("--xla_backend_optimization_level", str(SUITE_LLVM_LEVEL))]
if tuple(int(p) for p in _jaxlib_version.split(".")[:2]) >= (0, 7):
    _FLAGS.append(("--xla_cpu_use_fusion_emitters", "false"))
for _flag, _value in _FLAGS:
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {_flag}={_value}").strip()

# One run's processes (pytest-xdist's workers, and the subprocesses and notebook kernels the tests
# start, which inherit os.environ) share jax's persistent compilation cache, in a directory made
# fresh for the run: a quarter of the suite's compile requests are programs another test already
# compiled (1,695 hits of 7,048 in one run), and a hit skips XLA's compile. A hit is the program
# XLA compiled from the same HLO and compile options (the cache key also hashes XLA_FLAGS and
# each program's LLVM level), so no result changes. The directory is made by the first process
# that loads this file (xdist's controller, before its workers start) and removed at its exit;
# a user's own JAX_COMPILATION_CACHE_DIR is kept as it is.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="maxent_jax_tests_xla_cache_")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj


@contextlib.contextmanager
def llvm_level(level: int):
    """Programs compiled inside the block get XLA's LLVM optimisation level ``level`` instead of
    the suite's ``SUITE_LLVM_LEVEL``: for tests whose time is running compiled code (long fits,
    large batches), where level 0's unoptimised kernels would cost more than they save.

    XLA_FLAGS is read once per process, so this sets the level per compilation, on the compile
    options jax builds for each program (``jax._src.compiler.get_compile_options``; the public
    ``jax.jit(..., compiler_options=)`` reaches only the caller's own jit, not the library's).
    A program compiled before the block is reused as it is. Where a jax version lacks that
    function, or its options another field, the block changes nothing: the tests then run
    slower, never differently.
    """
    from jax._src import compiler

    original = getattr(compiler, "get_compile_options", None)
    if original is None:
        yield
        return

    def with_level(*args, **kwargs):
        options = original(*args, **kwargs)
        try:
            options.executable_build_options.debug_options.xla_backend_optimization_level = level
        except AttributeError:
            pass
        return options

    compiler.get_compile_options = with_level
    try:
        yield
    finally:
        compiler.get_compile_options = original


@pytest.fixture(autouse=True)
def _llvm_optimized(request):
    """Tests marked ``llvm_optimized`` compile at LLVM level 1 (see ``llvm_level``)."""
    if request.node.get_closest_marker("llvm_optimized") is None:
        yield
    else:
        with llvm_level(1):
            yield


@pytest.fixture
def x64():
    """Run the test body with jax_enable_x64 on (float64 everywhere)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(params=["jit", "nojit"])
def jit_mode(request):
    """Yields a wrapper: ``wrap(f)`` is ``jax.jit(f)`` or ``f`` run with jit disabled."""
    if request.param == "jit":
        yield jax.jit
    else:

        def run_eagerly(f):
            def g(*args, **kwargs):
                with jax.disable_jit():
                    return f(*args, **kwargs)

            return g

        yield run_eagerly


def random_dense(rng, S, A, *, num_successors=None, num_features=3, state_action_features=False,
                 masked=False, terminal=False, deterministic=False):
    """A random TabularMDP as NumPy arrays (float64), with optional masks and terminal states."""
    P = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            if deterministic:
                P[s, a, rng.integers(S)] = 1.0
            else:
                k = S if num_successors is None else min(num_successors, S)
                nxt = rng.choice(S, size=k, replace=False)
                P[s, a, nxt] = rng.dirichlet(np.ones(k))
    mask = np.ones((S, A), bool)
    if masked:
        mask = rng.random((S, A)) < 0.7
        mask[np.arange(S), rng.integers(A, size=S)] = True
        P = np.where(mask[..., None], P, 0.0)
    term = None
    if terminal:
        term = np.zeros(S, bool)
        term[rng.choice(S, size=max(1, S // 4), replace=False)] = True
    init = rng.dirichlet(np.ones(S))
    fshape = (S, A, num_features) if state_action_features else (S, num_features)
    feats = rng.normal(size=fshape)
    return dict(transitions=P, initial=init, features=feats, terminal=term,
                action_mask=mask if masked else None)


def make_dense(arrays):
    return mj.TabularMDP(**arrays)


def make_sparse(arrays):
    return mj.SparseMDP.from_dense(mj.TabularMDP(**arrays))


def pad_to_per_action(mdp):
    """``mdp`` (a SparseMDP) with unreachable states appended until it has S·A >=
    ``maxent_jax.mdp.PER_ACTION_MIN_ELEMENTS``, the size from which the engine runs its backups
    per action (one array [S] each) instead of on stacked planes. Each new state loops on
    itself under every action, has zero features and zero initial probability, and no original
    state leads to it: values, policies and log-likelihoods at the original states are those of
    ``mdp``. The layout then follows from the shapes, as it does for a user's large MDP: no
    monkeypatched threshold, no cleared jit caches (which would make the worker's later tests
    recompile everything)."""
    from maxent_jax import mdp as mdp_module

    S, A = mdp.num_states, mdp.num_actions
    S_big = -(-mdp_module.PER_ACTION_MIN_ELEMENTS // A)
    extra = S_big - S
    B = mdp.successors.shape[-1]
    loops = np.broadcast_to(np.arange(S, S_big)[:, None, None], (extra, A, B))
    prob = np.zeros((extra, A, B))
    prob[..., 0] = 1.0

    def cat(x, pad):
        return None if x is None else jnp.concatenate([jnp.asarray(x), jnp.asarray(pad, jnp.asarray(x).dtype)])

    features = None if mdp.features is None else cat(mdp.features, np.zeros((extra,) + mdp.features.shape[1:]))
    big = mj.SparseMDP(cat(mdp.successors, loops), cat(mdp.probabilities, prob), cat(mdp.initial, np.zeros(extra)),
                       action_mask=cat(mdp.mask, np.ones((extra, A), bool)), features=features,
                       terminal=None if mdp.terminal is None else cat(mdp.terminal, np.zeros(extra, bool)))
    assert big.planes().per_action and not mdp.planes().per_action
    return big


@pytest.fixture(params=["dense", "sparse"])
def mdp_kind(request):
    return make_dense if request.param == "dense" else make_sparse


@contextlib.contextmanager
def no_nan_debug():
    with jax.debug_nans(True):
        yield
