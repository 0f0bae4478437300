"""Shared fixtures: float64 switch, random MDP factories, jit / no-jit parametrisation."""

from __future__ import annotations

import contextlib
import os

# The suite's time is mostly XLA compiling many small programs once each (~75% of a heavy test's
# wall time; jax.monitoring's backend_compile_duration), not running them. Two settings cut that
# without changing what is computed (the tests compare against references with tolerances derived
# from the computation, so they hold under any compiler settings; tests/test_default_compiler.py
# checks the engine once under XLA's own defaults, the code a user's process runs):
# * jax's public ``jax_disable_most_optimizations``, set through its environment variable so that
#   the subprocesses and notebook kernels the tests start inherit it: LLVM does not optimise the
#   emitted kernels (level 0, no expensive passes); XLA's own HLO passes (fusion, simplification)
#   still run. The kernels then run slower, so the few tests whose time is running, not
#   compiling, are marked ``llvm_optimized`` and compile with jax's defaults (see ``llvm_level``).
# * two XLA:CPU flags: its older loop emitters instead of its MLIR fusion emitters
#   (``--xla_cpu_use_fusion_emitters=false``), and LLVM's code generated as one module, not split
#   into parts compiled on a thread pool (``--xla_cpu_parallel_codegen_split_count=1``): with both
#   cores busy with a test each, the split only adds work (-22% compile CPU time over 18 small
#   likelihood, gradient and Hessian programs, three runs each way). XLA aborts the process on a
#   flag it does not know (one that is removed, or one an older jaxlib never had), so a one-line
#   program is first compiled with each in a subprocess and a flag is set only where that succeeds.
# A user's own setting of either is kept. Both are set before jax creates its CPU backend (it
# reads XLA_FLAGS then); the probe runs once per test run (xdist's controller loads this file
# first, its workers inherit os.environ with the result).
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

# the XLA flags the suite sets where XLA takes them (their names, and the value set)
XLA_TEST_FLAGS = {"--xla_cpu_use_fusion_emitters": "false", "--xla_cpu_parallel_codegen_split_count": "1"}
_PROBED = "MAXENT_JAX_TESTS_XLA_FLAGS_PROBED"


def _xla_accepts(flag: str) -> bool:
    """Whether XLA compiles a one-line program with ``flag`` in XLA_FLAGS (in a subprocess)."""
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flag).strip(), JAX_PLATFORMS="cpu")
    code = "import jax, jax.numpy as jnp; jax.jit(lambda x: x + 1)(jnp.ones(2)).block_until_ready()"
    try:
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=120).returncode == 0
    except subprocess.TimeoutExpired:
        return False


if _PROBED not in os.environ:
    os.environ[_PROBED] = "1"
    wanted = [f"{k}={v}" for k, v in XLA_TEST_FLAGS.items() if k not in os.environ.get("XLA_FLAGS", "")]
    # both in one probe where XLA takes both (the usual case), else each on its own
    taken = wanted if wanted and _xla_accepts(" ".join(wanted)) else [f for f in wanted if _xla_accepts(f)]
    if taken:
        os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *taken]).strip()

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
    """Programs compiled inside the block get LLVM's optimisations when ``level`` >= 1 (jax's
    defaults) and the suite's unoptimised kernels when it is 0: for tests whose time is running
    compiled code (long fits, large batches), where unoptimised kernels would cost more than they
    save. Through jax's public ``jax_disable_most_optimizations``, read at each compilation (an
    on/off switch: level 1 and above mean XLA's default level). A program compiled before the
    block is reused as it is.
    """
    name = "jax_disable_most_optimizations"
    previous = jax.config.read(name)
    jax.config.update(name, level == 0)
    try:
        yield
    finally:
        jax.config.update(name, previous)


@pytest.fixture(autouse=True)
def _llvm_optimized(request):
    """Tests marked ``llvm_optimized`` compile with jax's default optimisations (see ``llvm_level``)."""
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


def random_dense(
    rng,
    S,
    A,
    *,
    num_successors=None,
    num_features=3,
    state_action_features=False,
    masked=False,
    terminal=False,
    deterministic=False,
):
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
    return dict(transitions=P, initial=init, features=feats, terminal=term, action_mask=mask if masked else None)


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
    big = mj.SparseMDP(
        cat(mdp.successors, loops),
        cat(mdp.probabilities, prob),
        cat(mdp.initial, np.zeros(extra)),
        action_mask=cat(mdp.mask, np.ones((extra, A), bool)),
        features=features,
        terminal=None if mdp.terminal is None else cat(mdp.terminal, np.zeros(extra, bool)),
    )
    assert big.planes().per_action and not mdp.planes().per_action
    return big


@pytest.fixture(params=["dense", "sparse"])
def mdp_kind(request):
    return make_dense if request.param == "dense" else make_sparse


@contextlib.contextmanager
def no_nan_debug():
    with jax.debug_nans(True):
        yield


@pytest.fixture(scope="module")
def problem():
    """A 3x3 grid world and three short demonstrations to its corner: ``(mdp, demos)``, for
    tests of fit's checks and its compiled-loop reuse."""
    from maxent_jax.envs import gridworld

    mdp = gridworld(3)
    demos = mj.Demonstrations([[0, 1, 2, 5, 8], [0, 3, 6, 7, 8], [4, 5, 8]], [[1, 1, 2, 2], [2, 2, 1, 1], [1, 2]])
    return mdp, demos
