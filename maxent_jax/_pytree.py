"""A frozen-dataclass pytree whose unflatten bypasses ``__init__``.

``jax.tree_util`` rebuilds a node on every ``jit``/``vmap``/``grad`` boundary. Our containers
normalise user input in ``__post_init__`` (lists to arrays, dtype canonicalisation); rebuilding
from leaves that are tracers (or ``object()`` sentinels in vmap's axis specs) must not run that
code again, so unflatten writes the fields directly.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass and register it as a pytree (all fields are children)."""
    cls = dataclasses.dataclass(frozen=True, eq=False, repr=True)(cls)
    names = tuple(f.name for f in dataclasses.fields(cls))

    def flatten_with_keys(obj):
        return [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in names], None

    def flatten(obj):
        return [getattr(obj, n) for n in names], None

    def unflatten(_, children):
        obj = object.__new__(cls)
        for n, c in zip(names, children):
            object.__setattr__(obj, n, c)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)

    def replace(self, **changes: Any):
        """A copy with ``changes`` applied (no re-validation, works with tracers)."""
        obj = object.__new__(cls)
        for n in names:
            object.__setattr__(obj, n, changes.pop(n) if n in changes else getattr(self, n))
        if changes:
            raise TypeError(f"{cls.__name__} has no fields {sorted(changes)}")
        return obj

    cls.replace = replace
    return cls
