"""The documentation: the site builds in strict mode, names every public object, and its examples run.

* ``mkdocs build --strict`` (mkdocs.yml at the repository root) fails on a broken link between
  docs pages, a missing anchor, a page left out of the nav, or an API-reference entry
  (``::: maxent_jax.x``) that does not resolve or does not render.
* Every name in the ``__all__`` of every public module (tests/test_public_api.py says which those
  are) has an entry in the built reference, under that module or under one that re-exports it;
  Sphinx roles in docstrings (:func:`fit`) render as links.
* Every parameter a docstring's ``Args:`` names exists in the signature (griffe's own check is off
  in mkdocs.yml because the docstrings group parameters: ``horizon, method: as in ...``).
* The ``Examples:`` sections of the docstrings run as doctests.
* README.md starts with the set-up commands that .ci/run runs; LICENSE and CITATION.cff match
  pyproject.toml.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import os
import pathlib
import re
import subprocess
import sys
import warnings

import pytest
from test_public_api import module_paths, public_modules, static_all

import maxent_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "maxent_jax"
# what must carry a runnable example
MUST_HAVE_EXAMPLES = (
    "soft_value_iteration",
    "state_visitation",
    "log_likelihood",
    "fit",
    "Demonstrations",
    "TabularMDP",
    "SparseMDP",
    "sample_demonstrations",
    "linear_reward",
)

# the tests that read the built site share one worker (pyproject.toml: --dist loadgroup), so the
# site (a strict build that executes the quickstart notebook) is built once per run, not once
# per worker
needs_site = pytest.mark.xdist_group("docs_site")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    # part of the "test" extra: a missing mkdocs is an install error, not a reason to skip
    import mkdocs  # noqa: F401

    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(ROOT / "mkdocs.yml"),
            "--site-dir",
            str(out),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    return out


@needs_site
def test_docs_build_strict(site):
    assert (site / "index.html").exists()
    assert (site / "reference" / "index.html").exists()


def _reference_ids(site) -> set[str]:
    html = "\n".join(p.read_text() for p in (site / "reference").rglob("*.html"))
    return set(re.findall(r'id="(maxent_jax(?:\.\w+)*)"', html))


@needs_site
def test_reference_names_every_public_object(site):
    """Each name of each public module's __all__ has an entry: under that module's path, or under
    another public module that exports the same object (``maxent_jax.fit`` for
    ``maxent_jax.train.fit``)."""
    ids = _reference_ids(site)
    paths = module_paths()
    modules = {m: importlib.import_module(m) for m in public_modules()}
    missing, checked = [], 0
    for name, module in modules.items():
        for n in static_all(paths[name]) or []:
            obj = getattr(module, n)
            where = {f"{name}.{n}"} | {f"{other}.{n}" for other, mod in modules.items() if getattr(mod, n, None) is obj}
            if inspect.ismodule(obj):
                where.add(obj.__name__)
            checked += 1
            if not where & ids:
                missing.append(f"{name}.{n}")
    assert checked > 150
    assert not missing, f"not in the API reference (docs/reference/*.md): {missing}"


@needs_site
def test_docstring_cross_references_are_links(site):
    """:class:`Demonstrations` in fit's docstring (docs/_ext/sphinx_roles.py) is a link to its
    entry, not inline code."""
    html = (site / "reference" / "fit" / "index.html").read_text()
    links = re.findall(
        r'<a class="autorefs autorefs-internal"[^>]*href="([^"]+)"[^>]*><code>Demonstrations</code></a>', html
    )
    assert links and all("mdp/#maxent_jax.Demonstrations" in h for h in links), links
    assert ":class:`" not in html and ":func:`" not in html


def test_documented_parameters_exist():
    import griffe  # installed with mkdocstrings[python]

    pkg = griffe.load(
        "maxent_jax",
        search_paths=[str(ROOT)],
        docstring_parser="google",
        docstring_options={"warn_missing_types": False, "warn_unknown_params": False},
    )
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
    """The front pages' quickstart runs: README.md's and docs/index.md's are the same code, run once."""
    codes = []
    for page in ("README.md", "docs/index.md"):
        text = (ROOT / page).read_text()
        start = text.index("```python\n", text.index("## Quickstart")) + len("```python\n")
        codes.append(text[start : text.index("```", start)])
    assert codes[0] == codes[1], "README.md and docs/index.md have different quickstarts"
    namespace: dict = {}
    with warnings.catch_warnings():  # a newcomer's first example runs without a warning
        warnings.simplefilter("error", UserWarning)
        exec(compile(codes[0], "README.md (quickstart)", "exec"), namespace)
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


def test_readme_starts_with_the_commands_ci_runs():
    """The README's first code block is the two set-up commands, and .ci/run runs the second: the
    same install and the same test command."""
    readme = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", readme, re.S)
    assert first and readme.index(first.group(0)) < readme.index("## "), "the commands come first"
    commands = [line for line in first.group(1).splitlines() if line and not line.startswith("#")]
    assert len(commands) == 2
    assert commands[0].endswith("python3 -m maxent_jax.demo")
    install, test = commands[1].split(" && ")
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert install in [line.replace(" --quiet", "") for line in ci], (install, ci)
    assert test in ci and test == "python3 -m pytest -n 2 -q"


def test_license_and_citation_match_pyproject():
    import tomllib
    import yaml

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"]["text"] == "Apache-2.0"
    license_text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in license_text and "Version 2.0, January 2004" in license_text
    assert "END OF TERMS AND CONDITIONS" in license_text
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["license"] == project["license"]["text"]
    assert cff["version"] == project["version"] == maxent_jax.__version__
