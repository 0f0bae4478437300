"""The native kernels' build (maxent_jax/_kernels/__init__.py): the cache key, the compiler
command, the fallbacks and their messages, the smoke test of a new library and jax.export.

Most tests fake the compiler with a shell script (``FAKE_MODE`` picks what it does) so that no
real compile happens; one test reads the library the real compiler built (built once per machine).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maxent_jax import _kernels

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# A stand-in compiler: logs each invocation's arguments (one line each) to $FAKE_LOG, answers
# --version and -### like clang (target cpu $FAKE_CPU), accepts the empty probe file unless told
# to reject a flag, and for the real compile does what $FAKE_MODE says: "fail" (exit 1 with a
# message on stderr), "trap" (objects are empty files; the link step builds $FAKE_TRAP_LIB's
# source, a library whose kernels execute an illegal instruction), anything else: exit 0.
FAKE = r"""#!/bin/bash
printf '%s\n' "$*" >> "$FAKE_LOG"
for a in "$@"; do
  case "$a" in
    --version) echo "fakecc version ${FAKE_VERSION:-1.0}"; exit 0;;
    -###) echo ' "/fake/bin/clang" "-cc1" "-triple" "x86_64-unknown-linux-gnu" "-target-cpu" "'"${FAKE_CPU:-fakecpu}"'" "-target-feature" "+fake" "-o" "/tmp/x.o"' >&2; exit 0;;
  esac
done
for a in "$@"; do
  if [ "$a" = "-march=native" ] && [ -n "$FAKE_REJECT_MARCH" ]; then echo "error: -march=native is not supported" >&2; exit 1; fi
  if [ "$a" = "-mcpu=native" ] && [ -n "$FAKE_REJECT_MCPU" ]; then echo "error: -mcpu=native is not supported" >&2; exit 1; fi
done
case " $* " in *" /dev/null "*) exit 0;; esac
out=""; prev=""; shared=""
for a in "$@"; do [ "$prev" = "-o" ] && out="$a"; [ "$a" = "-shared" ] && shared=1; prev="$a"; done
case "$FAKE_MODE" in
  fail) echo "fake error: boom in soft_backup.cc" >&2; exit 1;;
  trap) if [ -n "$shared" ]; then exec c++ -shared -fPIC -x c++ "$FAKE_TRAP_SRC" -o "$out"; else : > "$out"; fi;;
esac
exit 0
"""

# Every kernel symbol, as an XLA FFI handler (XLA_FFI_Error* (XLA_FFI_CallFrame*)) that traps.
TRAP_SRC = (
    'extern "C" {\n' + "".join(f"void* {s}(void*) {{ __builtin_trap(); }}\n" for s in _kernels.TARGETS.values()) + "}\n"
)


@pytest.fixture
def fake(tmp_path, monkeypatch):
    """The fake compiler as $CXX, a fresh $MAXENT_JAX_CACHE, and a reader of its log."""
    script = tmp_path / "fake cxx"  # a space in the path: $CXX is split as a shell would
    script.write_text(FAKE)
    script.chmod(0o755)
    log = tmp_path / "fake.log"
    monkeypatch.setenv("CXX", shlex.quote(str(script)))
    monkeypatch.setenv("MAXENT_JAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.setenv("FAKE_MODE", "fail")
    monkeypatch.delenv("MAXENT_JAX_CXXFLAGS", raising=False)
    for var in ("FAKE_REJECT_MARCH", "FAKE_REJECT_MCPU", "FAKE_CPU", "FAKE_VERSION"):
        monkeypatch.delenv(var, raising=False)

    class Fake:
        path = script

        @staticmethod
        def calls():
            return log.read_text().splitlines() if log.exists() else []

        @staticmethod
        def compiles():  # the real compile commands (not the probes)
            return [c for c in Fake.calls() if "soft_backup.cc" in c]

    yield Fake
    _kernels._arch_flags.cache_clear()
    _kernels._version.cache_clear()


def _build_failure():
    with pytest.raises(_kernels._BuildFailure) as info:
        _kernels._library()
    return info.value


def test_lowering_enabled_follows_jax_export_flag(monkeypatch):
    """Contexts faked with and without jax's flag, then the real ones: a primitive whose lowering
    records ``lowering_enabled(ctx)`` is lowered by ``jax.jit`` (True) and ``jax.export`` (False)."""
    from types import SimpleNamespace as NS

    from jax.extend.core import Primitive
    from jax.interpreters import mlir

    assert _kernels.lowering_enabled(NS(module_context=NS(lowering_parameters=NS(for_export=False))))
    assert not _kernels.lowering_enabled(NS(module_context=NS(lowering_parameters=NS(for_export=True))))
    assert _kernels.lowering_enabled(NS())  # no flag on this context: not an export

    seen = []
    prim = Primitive("maxent_test_lowering_enabled")
    prim.def_impl(lambda x: x)
    prim.def_abstract_eval(lambda x: jax.core.ShapedArray(x.shape, x.dtype))
    plain = mlir.lower_fun(lambda x: x, multiple_results=False)

    def lowering(ctx, x):
        seen.append(_kernels.lowering_enabled(ctx))
        return plain(ctx, x)

    mlir.register_lowering(prim, lowering)
    f = jax.jit(lambda x: prim.bind(x) + 1.0)
    x = jnp.arange(3.0)
    f.lower(x)
    jax.export.export(f)(x)
    assert seen == [True, False]
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    jax.jit(lambda x: prim.bind(x) * 2.0).lower(x)
    assert seen[-1] is False


def test_cxx_is_split_as_a_shell_would(fake, monkeypatch):
    """``CXX="<program> <word>"``: the program runs with the word as its first argument, in the
    probes and the compiles; ``compiler()`` gives the command back; a CXX naming no program is
    no compiler."""
    monkeypatch.setenv("CXX", f"{shlex.quote(str(fake.path))} --wrapped")
    assert _kernels._command() == [str(fake.path), "--wrapped"]
    assert shlex.split(_kernels.compiler()) == [str(fake.path), "--wrapped"]
    _build_failure()
    assert fake.compiles() and all(c.startswith("--wrapped ") for c in fake.calls())
    monkeypatch.setenv("CXX", str(fake.path.parent / "no-such-compiler") + " --wrapped")
    assert _kernels.compiler() is None and not _kernels.available()
    e = _build_failure()
    assert e.kind == "compiler" and "no-such-compiler" in _kernels._failure_message(e)
    assert "no C++ compiler found" in _kernels._failure_message(e)


def test_cache_key_is_what_the_compiler_resolves_native_to(fake, monkeypatch):
    """The flag is the one the compiler accepts (``-march=native``, else ``-mcpu=native``, else
    none: a portable build), and the library's name changes with what it resolves to for the
    CPU, the compiler's version and MAXENT_JAX_CXXFLAGS (which reach the compile and the link)."""

    def attempt():
        _kernels._arch_flags.cache_clear()
        _kernels._version.cache_clear()
        e = _build_failure()
        assert e.kind == "compile"
        return e.marker.name, fake.compiles()[-1].split()

    name, args = attempt()
    assert "-march=native" in args and "-O3" in args
    monkeypatch.setenv("FAKE_CPU", "othercpu")
    other, _ = attempt()
    assert other != name
    monkeypatch.setenv("FAKE_VERSION", "2.0")
    newer, _ = attempt()
    assert len({name, other, newer}) == 3
    monkeypatch.setenv("FAKE_REJECT_MARCH", "1")
    arm, args = attempt()
    assert "-mcpu=native" in args and "-march=native" not in args and arm not in (name, other, newer)
    monkeypatch.setenv("FAKE_REJECT_MCPU", "1")
    portable, args = attempt()
    assert not any(a.endswith("=native") for a in args) and "-O3" in args
    monkeypatch.setenv("MAXENT_JAX_CXXFLAGS", "-O1 -DMJ_TEST_FLAG")
    flagged, args = attempt()
    assert flagged != portable and args.index("-O1") > args.index("-O3") and "-DMJ_TEST_FLAG" in args
    monkeypatch.setenv("MAXENT_JAX_CXXFLAGS", "'unbalanced")
    assert "MAXENT_JAX_CXXFLAGS" in _kernels._failure_message(_build_failure())


def test_resolved_arch_reads_gcc_and_clang_driver_lines():
    gcc = (
        ' /usr/lib/gcc/x86_64-linux-gnu/12/cc1plus -quiet /dev/null "-march=znver3" -mmmx -mavx2 '
        '-mno-avx512er --param "l2-cache-size=1024" "-mtune=znver3" -o /tmp/ccX.s\n COLLECT_GCC_OPTIONS=x'
    )
    assert _kernels._resolved_arch(gcc) == (
        "-march=znver3 -mmmx -mavx2 -mno-avx512er --param l2-cache-size=1024 -mtune=znver3"
    )
    clang = ' "/usr/bin/clang-17" "-cc1" "-target-cpu" "neoverse-n1" "-target-feature" "+neon" "-o" "/tmp/a.o"'
    assert _kernels._resolved_arch(clang) == "-target-cpu neoverse-n1 -target-feature +neon"
    assert _kernels._resolved_arch(' "cc1plus" "-march=native"') == ""  # not resolved: no use as a key
    assert _kernels._resolved_arch("clang version 17\nTarget: x86_64") == ""


def test_a_failed_build_is_recorded_and_not_retried(fake, monkeypatch):
    """The compiler's stderr lands in a marker beside the library; the next attempt reads it
    instead of compiling (its message says which file to delete), until the file is removed."""
    first = _build_failure()
    assert len(fake.compiles()) == 2  # one object per dtype
    assert "boom in soft_backup.cc" in first.marker.read_text()
    message = _kernels._failure_message(first)
    for part in (
        "the compiler failed",
        "boom in soft_backup.cc",
        f"Compiler: {shlex.join(_kernels._command())}",
        f"cache: {first.cache}",
        str(first.marker),
        "delete that file",
        "CXX",
        "MAXENT_JAX_CACHE",
        "MAXENT_JAX_NATIVE=0",
    ):
        assert part in message, part
    again = _build_failure()
    assert again.kind == "recorded" and len(fake.compiles()) == 2 and again.marker == first.marker
    assert "boom in soft_backup.cc" in _kernels._failure_message(again)
    assert "an earlier process's build failed" in _kernels._failure_message(again)
    first.marker.unlink()
    assert _build_failure().kind == "compile" and len(fake.compiles()) == 4


def test_unwritable_cache_falls_back_to_a_temporary_directory(fake, monkeypatch, tmp_path, capsys):
    """MAXENT_JAX_CACHE under a regular file (not writable even by root): a one-line note and the
    build in a per-user temporary directory; with no writable temporary directory either, the
    failure says so (not that the compile failed)."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("MAXENT_JAX_CACHE", str(blocker / "cache"))
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(temp))
    e = _build_failure()
    note = [line for line in capsys.readouterr().err.splitlines() if "not writable" in line]
    assert len(note) == 1 and str(blocker / "cache") in note[0] and "MAXENT_JAX_CACHE" in note[0]
    assert e.kind == "compile" and e.cache == temp / f"maxent_jax-{os.getuid()}" and e.marker.exists()
    monkeypatch.setattr("tempfile.tempdir", str(blocker / "tmp"))
    e = _build_failure()
    assert e.kind == "cache"
    message = _kernels._failure_message(e)
    assert "no writable cache directory" in message and str(blocker / "cache") in message
    assert "compiler failed" not in message


def test_a_library_that_crashes_fails_its_smoke_test(fake, monkeypatch, capsys):
    """A build whose library executes an illegal instruction in every kernel: its test run in a
    child process dies by a signal; this process lives, records the failure and keeps no
    library under the final name. The build announces itself on stderr first."""
    src = fake.path.parent / "trap.cc"
    src.write_text(TRAP_SRC)
    monkeypatch.setenv("FAKE_MODE", "trap")
    monkeypatch.setenv("FAKE_TRAP_SRC", str(src))
    e = _build_failure()
    assert e.kind == "smoke", _kernels._failure_message(e)
    assert "killed by SIG" in e.detail and "killed by SIG" in e.marker.read_text()
    assert not list(e.cache.glob("*.so"))
    err = capsys.readouterr().err
    assert f"building the native CPU kernels with {shlex.join(_kernels._command())} into {e.cache}" in err
    assert "the built library failed its test run" in _kernels._failure_message(e)


def _run_python(args, env, tmp_path, timeout=600):
    env = dict(env, PYTHONPATH=os.pathsep.join([str(ROOT), str(HERE), env.get("PYTHONPATH", "")]))
    return subprocess.run(
        [sys.executable, *args], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=timeout
    )


USER_SCRIPT = """\
import sys, warnings, numpy as np, jax, jax.numpy as jnp
import maxent_jax as mj
mdp = mj.SparseMDP(np.array([[[0], [1]], [[1], [0]]]), np.ones((2, 2, 1)), initial=np.array([1.0, 0.0]))
solve = jax.jit(lambda r: mj.soft_value_iteration(mdp, r, horizon=3).policy)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    policy = solve(jnp.array([0.0, 1.0]))  # the user's line
ours = [w for w in caught if "soft-backup kernels" in str(w.message)]
print(json.dumps([[w.filename, w.lineno, w.category.__name__, str(w.message)] for w in ours]))
np.save(sys.argv[1], np.asarray(policy))
"""


def _jnp_policy(monkeypatch):
    """The user scripts' policy as XLA computes it without the kernels, here (the child processes
    inherit this process's compiler settings, so the two are the same program)."""
    import maxent_jax as mj

    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    mdp = mj.SparseMDP(np.array([[[0], [1]], [[1], [0]]]), np.ones((2, 2, 1)), initial=np.array([1.0, 0.0]))
    return np.asarray(jax.jit(lambda r: mj.soft_value_iteration(mdp, r, horizon=3).policy)(jnp.array([0.0, 1.0])))


def test_the_fallback_warning_names_the_users_line(fake, tmp_path, monkeypatch):
    """In a fresh process with a compiler that fails: one RuntimeWarning, attributed to the user's
    line that ran the jitted function (not maxent_jax's or jax's), and XLA's result."""
    script = tmp_path / "user.py"
    script.write_text("import json\n" + USER_SCRIPT)
    line = 1 + USER_SCRIPT.splitlines().index(next(s for s in USER_SCRIPT.splitlines() if "the user's line" in s)) + 1
    run = _run_python([str(script), str(tmp_path / "p.npy")], os.environ, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    ((filename, lineno, category, message),) = json.loads(run.stdout.splitlines()[-1])
    assert (Path(filename).resolve(), lineno, category) == (script.resolve(), line, "RuntimeWarning")
    assert "the compiler failed" in message and str(fake.path) in message
    assert "building the native CPU kernels with" in run.stderr  # the one-line note of the build
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), _jnp_policy(monkeypatch))


def test_warnings_as_errors_do_not_break_the_users_jit(fake, tmp_path, monkeypatch):
    """``python -W error``: the fallback's warning would raise inside the lowering rule; it is
    printed instead, and the jitted function returns XLA's result."""
    script = tmp_path / "user.py"
    script.write_text(
        textwrap.dedent("""\
        import sys, numpy as np, jax, jax.numpy as jnp
        import maxent_jax as mj
        mdp = mj.SparseMDP(np.array([[[0], [1]], [[1], [0]]]), np.ones((2, 2, 1)), initial=np.array([1.0, 0.0]))
        np.save(sys.argv[1], np.asarray(jax.jit(lambda r: mj.soft_value_iteration(mdp, r, horizon=3).policy)(
            jnp.array([0.0, 1.0]))))
        """)
    )
    run = _run_python(["-W", "error", str(script), str(tmp_path / "p.npy")], os.environ, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "building the native CPU soft-backup kernels failed" in run.stderr
    assert "warnings are errors" in run.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), _jnp_policy(monkeypatch))


@pytest.mark.skipif(_kernels.compiler() is None, reason="no C++ compiler here: nothing is built")
def test_the_smoke_test_passes_on_the_real_library_and_reaches_every_kernel():
    """The library the compiler builds here (the user cache's, built if missing) passes the test
    run that gates a new build, and that run's programs call every kernel: a kernel it did not
    reach would go untested before use."""
    library = _kernels._library()
    run = subprocess.run(
        [sys.executable, "-c", "from maxent_jax._kernels._smoke import main; main()"],
        env=_kernels._smoke_env(library),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads(run.stdout.splitlines()[-1]) == sorted(_kernels.TARGETS.values())


EXPORT_CHILD = """\
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
for name in ("ll", "grad"):
    exported = jax.export.deserialize(bytearray(open(f"{sys.argv[1]}/{name}.bin", "rb").read()))
    np.save(f"{sys.argv[1]}/{name}_child.npy", np.asarray(exported.call(np.load(f"{sys.argv[1]}/reward.npy"))))
"""


def test_jax_export_of_the_likelihood_and_its_gradient_runs_elsewhere(tmp_path):
    """``jax.export`` of ``log_likelihood`` and its gradient on a per-action sparse MDP (where the
    kernels run under ``jit``) serializes, and a fresh process that never imports maxent_jax
    runs the deserialized programs to this process's values."""
    pytest.importorskip("flatbuffers", reason="jax.export's serialization needs the flatbuffers package")
    import maxent_jax as mj
    from maxent_jax.mdp import PER_ACTION_MIN_ELEMENTS

    with jax.enable_x64(True):
        A, H = 2, 3
        S = -(-PER_ACTION_MIN_ELEMENTS // A)
        rng = np.random.default_rng(1)
        succ = rng.integers(0, S, size=(S, A, 1)).astype(np.int32)
        mdp = mj.SparseMDP(succ, np.ones((S, A, 1)), np.full(S, 1.0 / S))
        actions = rng.integers(0, A, size=(3, H))
        states = np.zeros((3, H + 1), np.int64)
        states[:, 0] = rng.integers(0, S, size=3)
        for t in range(H):
            states[:, t + 1] = succ[states[:, t], actions[:, t], 0]
        demos = mj.Demonstrations(states, actions)
        reward = rng.normal(size=S)
        ll = jax.jit(lambda r: mj.log_likelihood(mdp, r, demos, horizon=H))
        grad = jax.jit(jax.grad(lambda r: mj.log_likelihood(mdp, r, demos, horizon=H)))
        if _kernels.targets() is not None:  # the case this test is about: the kernels are on under jit
            assert any(t in grad.lower(reward).as_text() for t in _kernels.TARGETS.values())
        np.save(tmp_path / "reward.npy", reward)
        for name, f in (("ll", ll), ("grad", grad)):
            (tmp_path / f"{name}.bin").write_bytes(jax.export.export(f)(reward).serialize())
            np.save(tmp_path / f"{name}.npy", np.asarray(f(reward)))
    run = _run_python(["-c", EXPORT_CHILD, str(tmp_path)], os.environ, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    for name in ("ll", "grad"):
        np.testing.assert_allclose(
            np.load(tmp_path / f"{name}_child.npy"), np.load(tmp_path / f"{name}.npy"), rtol=1e-10, atol=1e-12
        )
