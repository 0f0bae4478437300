"""A griffe extension for the docs build: Sphinx roles in docstrings become links.

The docstrings are Google style but name other objects the Sphinx way (:func:`fit`,
:class:`~maxent_jax.SparseMDP`); Markdown would show the role literally. Once the package is
loaded, each role is rewritten, in the copy griffe renders (the source is untouched), to a
mkdocs-autorefs cross-reference to the object the name resolves to from where the docstring sits
(``fit`` in a function of ``maxent_jax.train`` is ``maxent_jax.train.fit``; mkdocstrings registers
each rendered object under its public and its canonical path). The reference is ``optional``: a
name that is not rendered anywhere (a private helper, another package) stays inline code rather
than failing the strict build. tests/test_docs.py checks that the links render.
"""

from __future__ import annotations

import html
import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|mod|data|obj|exc|const):`(~?)([^`]+)`")


def _identifier(obj: griffe.Object, target: str) -> str | None:
    if target.startswith("maxent_jax"):
        return target
    for scope in (obj, obj.parent):
        if scope is None:
            continue
        try:
            return scope.resolve(target)
        except Exception:  # griffe.NameResolutionError, or an unloaded alias
            continue
    return None


def _rewrite(obj: griffe.Object) -> None:
    def link(match: re.Match) -> str:
        tilde, target = match.groups()
        shown = target.rsplit(".", 1)[-1] if tilde else target
        identifier = _identifier(obj, target)
        if identifier is None or not identifier.startswith("maxent_jax"):
            return f"`{shown}`"
        return (f'<autoref identifier="{html.escape(identifier)}" optional>'
                f"<code>{html.escape(shown)}</code></autoref>")

    if obj.docstring is not None:
        obj.docstring.value = _ROLE.sub(link, obj.docstring.value)


def _walk(obj: griffe.Object, seen: set) -> None:
    if id(obj) in seen:
        return
    seen.add(id(obj))
    _rewrite(obj)
    for member in obj.members.values():
        if not member.is_alias:
            _walk(member, seen)


class SphinxRoles(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        _walk(pkg, set())
