"""The public surface: which modules are public, that each declares it with ``__all__``, that every
name in it exists, and that no module reaches into another public module's underscore names.

A module is public when no part of its dotted name starts with ``_``. Its ``__all__`` is what a
user may rely on; tests/test_docs.py checks that each of those names has an entry in the built
API reference. The source is read with ``ast``, so an import inside a function counts too.
Engine code shared between modules lives in private modules (``maxent_jax._soft_values``), where
its names need no underscore.
"""

from __future__ import annotations

import ast
import importlib
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "maxent_jax"

# scripts run as ``python3 -m maxent_jax.experiments.<name>`` (documented by their --help and the
# guides), not imported: no __all__ needed
SCRIPTS = ("maxent_jax.experiments",)


def module_paths() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = ("maxent_jax",) + path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def is_public(name: str) -> bool:
    return not any(part.startswith("_") for part in name.split("."))


def public_modules() -> list[str]:
    return [m for m in module_paths() if is_public(m) and not m.startswith(SCRIPTS)]


def static_all(path: pathlib.Path):
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return list(ast.literal_eval(node.value))
    return None


def test_public_modules_are_found():
    mods = public_modules()
    for name in (
        "maxent_jax",
        "maxent_jax.batched",
        "maxent_jax.checkpoint",
        "maxent_jax.sweep",
        "maxent_jax.envs.gridworlds",
        "maxent_jax.envs.highway",
        "maxent_jax.routing.plot",
    ):
        assert name in mods
    assert not any(m.startswith("maxent_jax._") for m in mods)


def test_every_public_module_has_all():
    paths = module_paths()
    missing = {m for m in public_modules() if static_all(paths[m]) is None}
    assert not missing, f"public modules without __all__: {sorted(missing)}"


@pytest.mark.parametrize("module", public_modules())
def test_all_names_exist_and_are_unique(module):
    names = static_all(module_paths()[module])
    assert names is not None, f"{module} has no __all__"
    mod = importlib.import_module(module)
    assert len(names) == len(set(names)), f"{module}.__all__ repeats a name"
    absent = [n for n in names if not hasattr(mod, n)]
    assert not absent, f"{module}.__all__ names what it does not define: {absent}"
    private = [n for n in names if n.startswith("_")]
    assert not private, f"{module}.__all__ exports underscore names: {private}"


def _target(importer: str, path: pathlib.Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = importer if path.name == "__init__.py" else importer.rsplit(".", 1)[0]
    base = package.split(".")[: len(package.split(".")) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def private_imports(paths: dict[str, pathlib.Path]) -> set[tuple[str, str, str]]:
    """``(importer, public module, name)`` for every ``from public import _name`` and every
    ``public_alias._name`` in the package, the importer being another module."""
    found = set()
    for importer, path in paths.items():
        tree = ast.parse(path.read_text())
        aliases = {}  # local name -> the package module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in paths and a.asname:
                        aliases[a.asname] = a.name
                    elif not a.asname and a.name.split(".")[0] in paths:  # `import maxent_jax.x` binds maxent_jax
                        aliases[a.name.split(".")[0]] = a.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom):
                target = _target(importer, path, node)
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    if sub in paths:
                        aliases[a.asname or a.name] = sub
                    elif (
                        target in paths
                        and target != importer
                        and is_public(target)
                        and a.name.startswith("_")
                        and not a.name.startswith("__")
                    ):
                        found.add((importer, target, a.name))

        def module_of(expr):
            """The package module an expression names (``alias`` or ``alias.sub.module``), or None."""
            if isinstance(expr, ast.Name):
                return aliases.get(expr.id)
            if isinstance(expr, ast.Attribute):
                base = module_of(expr.value)
                if base and f"{base}.{expr.attr}" in paths:
                    return f"{base}.{expr.attr}"
            return None

        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                target = module_of(node.value)
                if (
                    target and target != importer and is_public(target) and f"{target}.{node.attr}" not in paths
                ):  # a private submodule
                    found.add((importer, target, node.attr))
    return found


def test_the_private_import_finder_finds_every_form(tmp_path):
    pkg = tmp_path / "maxent_jax"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "planning.py").write_text("def _helper(): pass\n")
    (pkg / "_engine.py").write_text("def _inner(): pass\n")
    (pkg / "a.py").write_text("from maxent_jax.planning import _helper\n")
    (pkg / "b.py").write_text("from maxent_jax import planning\nplanning._helper()\n")
    (pkg / "c.py").write_text("from . import _engine\n_engine._inner()\nfrom maxent_jax._engine import _inner\n")
    (pkg / "d.py").write_text("import maxent_jax as mj\nimport maxent_jax.planning\nmj.planning._helper()\n")
    (pkg / "e.py").write_text("import maxent_jax.planning\nmaxent_jax.planning._helper()\n")
    paths = {
        "maxent_jax": pkg / "__init__.py",
        **{f"maxent_jax.{p.stem}": p for p in pkg.glob("[!_]*.py")},
        "maxent_jax._engine": pkg / "_engine.py",
    }
    assert private_imports(paths) == {
        ("maxent_jax.a", "maxent_jax.planning", "_helper"),
        ("maxent_jax.b", "maxent_jax.planning", "_helper"),
        ("maxent_jax.d", "maxent_jax.planning", "_helper"),
        ("maxent_jax.e", "maxent_jax.planning", "_helper"),
    }


def test_no_module_imports_another_public_modules_private_names():
    found = private_imports(module_paths())
    assert not found, (
        "imports of another public module's underscore names (move the name to a "
        f"private module, or make it public): {sorted(found)}"
    )


def test_import_paths_in_use_keep_working():
    from maxent_jax.envs.gridworld import grid_coordinates  # the module's former name
    from maxent_jax.envs.gridworld import gridworld as gridworld_too

    import maxent_jax
    from maxent_jax import batched, checkpoint, envs, plotting, routing, sharding, sweep  # noqa: F401
    from maxent_jax.envs import gridworld
    from maxent_jax.routing import plot

    assert callable(gridworld) and gridworld is gridworld_too is envs.gridworlds.gridworld
    assert envs.gridworld is gridworld  # the function, not a module, as before
    assert envs.gridworlds.grid_coordinates is grid_coordinates
    assert importlib.import_module("maxent_jax.envs.gridworlds") is envs.gridworlds
    assert routing.plot is plot and "plot" in routing.__all__
    assert {"time_costs", "candidate_log_partitions"} <= set(routing.__all__)
    assert maxent_jax.batched is batched
