"""A griffe extension for the docs build: render Sphinx roles in docstrings as inline code.

The docstrings are Google style but name other objects the Sphinx way (:func:`fit`,
:class:`~maxent_jax.SparseMDP`); Markdown would show the role literally. This rewrites each role to
`` `fit` `` / `` `SparseMDP` `` in the copy griffe renders (the source is untouched).
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|mod|data|obj|exc|const):`(~?)([^`]+)`")


def _code(match: re.Match) -> str:
    tilde, target = match.groups()
    return f"`{target.rsplit('.', 1)[-1] if tilde else target}`"


class SphinxRoles(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:  # griffe >= 1.x
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(_code, obj.docstring.value)

    # older griffe calls the kind-specific hooks only
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        self.on_object(obj=obj)
