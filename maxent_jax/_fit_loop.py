"""What ``fit`` and ``sweep`` share around their compiled loops: optimizers as static arguments
that compare equal when built alike (:class:`OptimizerKey`), and the chunks and tqdm bar of
``progress=True``.
"""

from __future__ import annotations

import collections
import functools
import types
from typing import Callable, Optional

import jax
import numpy as np


class _Identity:
    """A part of an optimizer compared by identity (what the structure cannot see into)."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, _Identity) and other.obj is self.obj


_ARRAY_BY_VALUE = 4096  # larger arrays in an optimizer's closures are compared by identity
_DEPTH = 64


def structure(x, found, depth=0, active=()):
    """A hashable description of ``x`` that is equal for two objects that compute alike.

    Functions (optax's ``init`` / ``update`` are closures) by code object, globals, defaults and
    the contents of their closure cells, recursively; numbers and strings by type and value; NumPy
    and concrete jax arrays up to ``_ARRAY_BY_VALUE`` entries by dtype, shape and bytes; tuples
    (named ones with their type), lists, dicts and ``functools.partial`` element by element.
    Anything else (tracers, larger arrays, objects of other classes) is compared by identity;
    tracers are also appended to ``found``.
    """
    if isinstance(x, (type(None), bool, int, str, bytes)):
        return (type(x), x)
    if isinstance(x, float):
        return (float, x.hex())  # -0.0 and NaN distinct from 0.0 and equal to themselves
    if isinstance(x, complex):
        return (complex, x.real.hex(), x.imag.hex())
    if isinstance(x, jax.core.Tracer):
        found.append(x)
        return _Identity(x)
    if depth > _DEPTH:
        return _Identity(x)
    if id(x) in active:
        return ("cycle", active.index(id(x)))
    active = active + (id(x),)
    rec = functools.partial(structure, found=found, depth=depth + 1, active=active)
    if isinstance(x, types.FunctionType):
        cells = []
        for c in x.__closure__ or ():
            try:
                cells.append(rec(c.cell_contents))
            except ValueError:  # an empty cell
                cells.append(("empty",))
        return (
            "function",
            x.__code__,
            _Identity(x.__globals__),
            rec(x.__defaults__),
            rec(x.__kwdefaults__),
            tuple(cells),
        )
    if isinstance(x, functools.partial):
        return ("partial", type(x), rec(x.func), rec(x.args), rec(x.keywords))
    if isinstance(x, types.MethodType):
        return ("method", rec(x.__func__), rec(x.__self__))
    if isinstance(x, (tuple, list)):
        return (type(x), tuple(rec(v) for v in x))
    if isinstance(x, dict):
        return (type(x), tuple((rec(k), rec(v)) for k, v in x.items()))
    if isinstance(x, np.dtype):
        return (np.dtype, x.str)
    if isinstance(x, (np.ndarray, np.generic, jax.Array)) and np.size(x) <= _ARRAY_BY_VALUE:
        a = np.asarray(x)
        return (type(x), a.dtype.str, a.shape, a.tobytes())
    return _Identity(x)


class OptimizerKey:
    """An optimizer as a static argument of the compiled loops: two optimizers built alike
    (``optax.lbfgs()`` written twice, ``optax.adam(1e-2)`` in a loop) hash and compare equal, so
    the second ``fit`` reuses the first's compiled program. Equality is that of
    :func:`structure`: an optimizer whose closures hold something it cannot compare (an object
    of another class, an array of more than ``_ARRAY_BY_VALUE`` entries, a tracer) equals
    another only where they share that very object."""

    __slots__ = ("optimizer", "structure", "tracers", "_hash")

    def __init__(self, optimizer):
        found = []
        self.optimizer = optimizer
        self.structure = structure(optimizer, found)
        self.tracers = bool(found)
        self._hash = hash(self.structure)

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, OptimizerKey) and (
            other.optimizer is self.optimizer or other.structure == self.structure
        )


KEYS_KEPT = 32  # distinct optimizers whose compiled loops are kept
keys_seen: "collections.OrderedDict[OptimizerKey, None]" = collections.OrderedDict()
_evictions: list = []


def on_eviction(clear: Callable[[], None]) -> None:
    """Call ``clear()`` whenever the kept keys overflow: the owner of programs compiled per
    optimizer key (``train``'s loops) drops them there."""
    _evictions.append(clear)


def optimizer_key(optimizer) -> Optional[OptimizerKey]:
    """The static-argument form of ``optimizer`` (None stays None). The compiled loops are kept
    for the last ``KEYS_KEPT`` distinct optimizers: one more drops the loops' caches (jax keeps
    each static argument's programs until then), so memory stays bounded however many distinct
    optimizers a long session builds."""
    if optimizer is None:
        return None
    key = OptimizerKey(optimizer)
    if key.tracers:  # built inside a trace: no program outlives it, nothing to remember
        return key
    if key in keys_seen:
        keys_seen.move_to_end(key)
        return key
    keys_seen[key] = None
    if len(keys_seen) > KEYS_KEPT:
        keys_seen.clear()
        keys_seen[key] = None
        for clear in _evictions:
            clear()
    return key


def unwrap(optimizer):
    """The optax transformation of an :class:`OptimizerKey`, or ``optimizer`` itself."""
    return optimizer.optimizer if isinstance(optimizer, OptimizerKey) else optimizer


def chunking(steps: int, progress: bool) -> int:
    """Size of each compiled chunk: all steps, or a divisor of ``steps`` near steps / 20."""
    if not progress:
        return steps
    for size in range(max(1, steps // 20), steps + 1):
        if steps % size == 0:
            return size
    return steps


def progress_bar(total: int, desc: str):
    """A tqdm bar whose first chunk (where XLA compiles) is labelled instead of timed."""
    from tqdm.auto import tqdm

    # smoothing=0: the rate is the mean over the timed steps (an exponential average would keep
    # the compiling chunk's)
    bar = tqdm(total=total, desc=desc, unit="step", smoothing=0)
    bar.set_postfix_str("compiling…")
    return bar


def chunk_done(bar, i: int, chunk: int, *, loss=None) -> None:
    """Advance the bar by one chunk; after the first (compiling) one, its rate and ETA restart
    from the steps that follow, so they measure running, not compiling."""
    bar.update(chunk)
    if i == 0 and not bar.disable:  # a disabled bar (TQDM_DISABLE=1) keeps no clock
        bar.initial = bar.n  # tqdm's rate is (n - initial) / elapsed
        bar.start_t = bar.last_print_t = bar._time()
        bar.last_print_n = bar.n
    if loss is not None:
        bar.set_postfix(loss=loss)
    else:
        bar.set_postfix_str("")
