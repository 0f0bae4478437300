"""The documentation: the site builds in strict mode, names every public object, and its examples run.

* ``mkdocs build --strict`` (mkdocs.yml at the repository root) fails on a broken link between
  docs pages, a missing anchor, a page left out of the nav, or an API-reference entry
  (``::: maxent_jax.x``) that does not resolve or does not render.
* Every name in ``maxent_jax.__all__`` and in the ``__all__`` of the public submodules has an entry
  in the built reference.
* Every parameter a docstring's ``Args:`` names exists in the signature (griffe's own check is off
  in mkdocs.yml because the docstrings group parameters: ``horizon, method: as in ...``).
* The ``Examples:`` sections of the docstrings run as doctests.
"""

from __future__ import annotations

import ast
import doctest
import importlib
import os
import pathlib
import re
import subprocess
import sys

import pytest

import maxent_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "maxent_jax"

# the public submodules with their own reference entries (their __all__ is read from the source)
SUBMODULES = ("routing", "sweep", "sharding", "plotting", "envs.toy_text")
# what must carry a runnable example
MUST_HAVE_EXAMPLES = (
    "soft_value_iteration", "state_visitation", "log_likelihood", "fit", "Demonstrations",
    "TabularMDP", "SparseMDP", "sample_demonstrations", "linear_reward",
)


def _static_all(module: str) -> list[str]:
    path = PACKAGE.joinpath(*module.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return list(ast.literal_eval(node.value))
    raise AssertionError(f"maxent_jax.{module} has no __all__")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    # part of the "test" extra: a missing mkdocs is an install error, not a reason to skip
    import mkdocs  # noqa: F401
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict",
         "--config-file", str(ROOT / "mkdocs.yml"), "--site-dir", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    return out


def test_docs_build_strict(site):
    assert (site / "index.html").exists()
    assert (site / "reference" / "index.html").exists()


def test_reference_names_every_public_object(site):
    html = "\n".join(p.read_text() for p in (site / "reference").rglob("*.html"))
    wanted = [f"maxent_jax.{n}" for n in maxent_jax.__all__]
    for module in SUBMODULES:
        wanted += [f"maxent_jax.{module}.{n}" for n in _static_all(module)]
    missing = [n for n in wanted if f'id="{n}"' not in html]
    assert not missing, f"not in the API reference (docs/reference/*.md): {missing}"


def test_documented_parameters_exist():
    import griffe  # installed with mkdocstrings[python]
    pkg = griffe.load("maxent_jax", search_paths=[str(ROOT)], docstring_parser="google",
                      docstring_options={"warn_missing_types": False, "warn_unknown_params": False})
    bad, checked = [], 0

    def walk(obj):
        nonlocal checked
        for member in obj.members.values():
            if member.is_alias:
                continue
            if member.is_module or member.is_class:
                walk(member)
            if not (member.is_function and member.docstring):
                continue
            names = {p.name for p in member.parameters}
            for section in member.docstring.parsed:
                if section.kind.value != "parameters":
                    continue
                for param in section.value:
                    for name in param.name.split(","):
                        checked += 1
                        if name.strip().lstrip("*") not in names:
                            bad.append(f"{member.path} (line {member.lineno}): {name.strip()!r}")

    walk(pkg)
    assert checked > 100
    assert not bad, "docstring parameters that are not in the signature:\n" + "\n".join(bad)


def _modules_with_examples() -> list[str]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if ">>>" in path.read_text():
            parts = ("maxent_jax",) + path.relative_to(PACKAGE).with_suffix("").parts
            out.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return out


def test_docstring_examples():
    finder, runner = doctest.DocTestFinder(), doctest.DocTestRunner()
    have = set()
    for name in _modules_with_examples():
        module = importlib.import_module(name)
        for test in finder.find(module, name):
            if test.examples:
                have.add(test.name.rsplit(".", 1)[-1])
                runner.run(test)
    results = runner.summarize(verbose=False)
    assert results.failed == 0, f"{results.failed} of {results.attempted} docstring examples failed (above)"
    missing = sorted(set(MUST_HAVE_EXAMPLES) - have)
    assert not missing, f"no Examples: section in {missing}"


def test_quickstart_runs():
    """The front pages' quickstart runs: README.md's and docs/index.md's, the same code (one test,
    so that the second reuses the first's compiled programs)."""
    codes = []
    for page in ("README.md", "docs/index.md"):
        text = (ROOT / page).read_text()
        start = text.index("```python\n", text.index("## Quickstart")) + len("```python\n")
        codes.append((page, text[start:text.index("```", start)]))
    assert codes[0][1] == codes[1][1], "README.md and docs/index.md have different quickstarts"
    for page, code in codes:
        namespace: dict = {}
        exec(compile(code, f"{page} (quickstart)", "exec"), namespace)
        assert namespace["result"].reward.shape == (namespace["mdp"].num_states,)
        assert bool(namespace["result"].history.finite.all())


def _github_slug(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("page", ["README.md", "benchmarks/README.md"])
def test_links_outside_the_site_resolve(page):
    """README.md and benchmarks/README.md are read on GitHub, not built: check their relative links."""
    source = ROOT / page
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", source.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        file = (source.parent / path).resolve() if path else source
        if not file.exists():
            bad.append(f"{target}: no such file")
        elif anchor and file.suffix == ".md":
            slugs = {_github_slug(h) for h in re.findall(r"^#+ (.+)$", file.read_text(), re.M)}
            if anchor not in slugs:
                bad.append(f"{target}: no heading with that anchor")
    assert not bad, f"broken links in {page}: {bad}"
