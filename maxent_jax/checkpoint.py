"""Checkpoints of a fit: reward parameters, optimizer state and training history.

A checkpoint is one ``.npz`` file (a zip of ``.npy`` arrays, readable without pickle) holding

* every array leaf of ``params``, ``opt_state`` and ``history`` under a numbered key, and
* a JSON header (stored as a ``uint8`` array) describing the pytree structure of each part
  (dicts, lists, tuples, NamedTuples such as optax's states or ``maxent_jax.History``, ``None``),
  the shape and dtype of every leaf, free-form ``metadata`` and a SHA-256 digest of the payload.

Writes are atomic: the file is written to a temporary file in the target directory, flushed and
fsync'ed, then moved over the target with ``os.replace``. A crash (or an exception) mid-save leaves
the previous checkpoint untouched and no partial file under the target name. ``load_checkpoint``
verifies the digest, so a file damaged afterwards raises ``ValueError`` instead of loading garbage.

``fit_with_checkpoints`` runs ``maxent_jax.fit`` in chunks of steps, saving after each chunk and
resuming from the file when it exists; because ``fit`` accepts ``params=`` and ``opt_state=``, the
resumed run follows exactly the path of an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import pathlib
import stat
import sys
import tempfile
import zipfile
from typing import Any, Callable, NamedTuple, Optional, Union

import jax
import numpy as np

__all__ = ["Checkpoint", "fit_with_checkpoints", "load_checkpoint", "save_checkpoint"]

PathLike = Union[str, os.PathLike]

_FORMAT = "maxent-jax-checkpoint"
_VERSION = 1
_HEADER_KEY = "__header__"
_PARTS = ("params", "opt_state", "history")


class Checkpoint(NamedTuple):
    """What ``load_checkpoint`` returns.

    Attributes:
      params: reward parameters (a pytree of arrays).
      opt_state: optimizer state (e.g. an optax state), or None.
      history: training history (e.g. ``maxent_jax.History`` with ``[steps]`` leaves), or None.
      step: number of optimisation steps done so far (int), or None.
      metadata: JSON-compatible dict saved with the checkpoint (``{}`` when none).
    """

    params: Any
    opt_state: Any = None
    history: Any = None
    step: Optional[int] = None
    metadata: dict = {}


# ----------------------------------------------------------------------------------------------
# pytree structure <-> JSON


def _is_namedtuple(x: Any) -> bool:
    return isinstance(x, tuple) and hasattr(type(x), "_fields")


def _encode(node: Any, leaves: list, where: str) -> Any:
    """JSON description of ``node``; array leaves are appended to ``leaves``."""
    if node is None:
        return {"t": "none"}
    if isinstance(node, dict):
        for k in node:
            if not isinstance(k, str):
                raise ValueError(f"{where}: dict keys must be str to be saved, got {k!r}")
        return {"t": "dict", "k": list(node), "c": [_encode(node[k], leaves, f"{where}[{k!r}]") for k in node]}
    if _is_namedtuple(node):
        cls = type(node)
        return {
            "t": "namedtuple",
            "m": cls.__module__,
            "q": cls.__qualname__,
            "f": list(cls._fields),
            "c": [_encode(v, leaves, f"{where}.{f}") for f, v in zip(cls._fields, node)],
        }
    if isinstance(node, (list, tuple)):
        return {
            "t": "list" if isinstance(node, list) else "tuple",
            "c": [_encode(v, leaves, f"{where}[{i}]") for i, v in enumerate(node)],
        }
    if isinstance(node, jax.core.Tracer):
        raise ValueError(f"{where}: cannot save a traced value (call save_checkpoint outside jit)")
    if isinstance(node, (bool, int, float, complex, np.ndarray, np.generic, jax.Array)):
        arr = np.asarray(jax.device_get(node))
        if arr.dtype == object or arr.dtype.kind not in "biufc":
            raise ValueError(f"{where}: cannot save an array of dtype {arr.dtype}")
        leaves.append(arr)
        return {
            "t": "leaf",
            "i": len(leaves) - 1,
            "shape": list(arr.shape),
            "dtype": arr.dtype.str,
            "py": type(node).__name__ if isinstance(node, (bool, int, float, complex)) else None,
        }
    raise ValueError(
        f"{where}: cannot save a pytree node of type {type(node).__module__}."
        f"{type(node).__qualname__}; supported: dict (str keys), list, tuple, NamedTuple, None, "
        "arrays and Python numbers"
    )


def _resolve_namedtuple(module: str, qualname: str, fields: list, where: str):
    # Only classes of modules that are already imported, and only NamedTuple classes: loading a
    # checkpoint never imports code by itself.
    mod = sys.modules.get(module)
    obj = mod
    for part in qualname.split("."):
        obj = getattr(obj, part, None) if obj is not None else None
    if obj is None or not (
        isinstance(obj, type) and issubclass(obj, tuple) and list(getattr(obj, "_fields", ())) == list(fields)
    ):
        if module not in sys.modules:
            try:  # the class may live in a module that is simply not imported yet
                importlib.import_module(module.split(".")[0])
            except ImportError:
                pass
            if module in sys.modules:
                return _resolve_namedtuple(module, qualname, fields, where)
        return None
    return obj


def _decode(spec: Any, leaves: list, where: str) -> Any:
    t = spec["t"]
    if t == "none":
        return None
    if t == "leaf":
        arr = leaves[spec["i"]]
        if spec.get("py") in ("bool", "int", "float", "complex"):
            return {"bool": bool, "int": int, "float": float, "complex": complex}[spec["py"]](arr.item())
        return arr
    if t == "dict":
        return {k: _decode(c, leaves, f"{where}[{k!r}]") for k, c in zip(spec["k"], spec["c"])}
    children = [_decode(c, leaves, f"{where}[{i}]") for i, c in enumerate(spec["c"])]
    if t == "list":
        return children
    if t == "tuple":
        return tuple(children)
    if t == "namedtuple":
        cls = _resolve_namedtuple(spec["m"], spec["q"], spec["f"], where)
        if cls is None:
            # Unknown class: keep the data, as a dict of its fields.
            return dict(zip(spec["f"], children))
        return cls(*children)
    raise ValueError(f"{where}: unknown node type {t!r} in checkpoint header")


def _digest(leaves: list) -> str:
    h = hashlib.sha256()
    for arr in leaves:
        h.update(arr.dtype.str.encode())
        h.update(repr(arr.shape).encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# public API


def save_checkpoint(
    path: PathLike,
    *,
    params: Any,
    opt_state: Any = None,
    history: Any = None,
    step: Optional[int] = None,
    metadata: Optional[dict] = None,
) -> pathlib.Path:
    """Atomically write a checkpoint to ``path`` (a ``.npz`` file; the suffix is not added).

    Args:
      path: target file. Its directory must exist.
      params: reward parameters, a pytree of arrays (dict / list / tuple / NamedTuple / None).
      opt_state: optimizer state, e.g. ``FitResult.opt_state`` (optax states are NamedTuples).
      history: training history, e.g. ``FitResult.history`` (``History`` with ``[steps]`` leaves).
      step: optimisation steps done so far (defaults to the length of ``history.loss`` when
        ``history`` has a ``loss`` field, else None).
      metadata: JSON-serialisable dict stored verbatim (hyperparameters, git hash, ...).

    Returns:
      The path written.

    Raises:
      ValueError: unsupported pytree nodes, non-numeric leaves, traced values, metadata that is not
        JSON-serialisable, or a missing directory.
    """
    path = pathlib.Path(path)
    directory = path.parent if str(path.parent) else pathlib.Path(".")
    if not directory.is_dir():
        raise ValueError(f"save_checkpoint: directory {str(directory)!r} does not exist")
    if step is None and history is not None and hasattr(history, "loss"):
        step = int(np.shape(history.loss)[0]) if np.ndim(history.loss) else None
    if step is not None:
        if isinstance(step, bool) or int(step) != step or step < 0:
            raise ValueError(f"save_checkpoint: step must be a non-negative int, got {step!r}")
        step = int(step)
    try:
        meta_json = json.dumps({} if metadata is None else metadata)
    except (TypeError, ValueError) as e:
        raise ValueError(f"save_checkpoint: metadata is not JSON-serialisable: {e}") from None
    if metadata is not None and not isinstance(metadata, dict):
        raise ValueError(f"save_checkpoint: metadata must be a dict, got {type(metadata).__name__}")

    leaves: list = []
    specs = {name: _encode(part, leaves, name) for name, part in zip(_PARTS, (params, opt_state, history))}
    header = {
        "format": _FORMAT,
        "version": _VERSION,
        "structure": specs,
        "step": step,
        "metadata": json.loads(meta_json),
        "num_leaves": len(leaves),
        "sha256": _digest(leaves),
    }
    arrays = {f"leaf_{i}": arr for i, arr in enumerate(leaves)}
    arrays[_HEADER_KEY] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)

    def write(f):
        np.savez(f, **arrays)

    atomic_write(path, write)
    return path


def _umask() -> int:
    """The process umask (read by setting and restoring it: POSIX offers no read-only call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _target_mode(path: pathlib.Path) -> int:
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return 0o666 & ~_umask()


def atomic_write(path: pathlib.Path, write, *, durable: bool = True) -> None:
    """Write ``path`` atomically: ``write(file)`` fills a temp file beside it, then ``os.replace``.

    A crash mid-write leaves the old file (or none) in place, never a partial one. With
    ``durable`` the data and the rename are fsynced. The file gets the mode ``open()`` would give
    it: an existing file's mode is kept, a new one gets 0o666 less the umask (0644 under 022);
    ``mkstemp``'s private 0600 would otherwise survive the rename.
    """
    path = pathlib.Path(path)
    directory = path.parent if str(path.parent) else pathlib.Path(".")
    mode = _target_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as f:
            write(f)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    if durable:
        try:  # make the rename itself durable
            dir_fd = os.open(directory, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError:
            pass


def load_checkpoint(path: PathLike, *, like: Any = None) -> Checkpoint:
    """Read a checkpoint written by ``save_checkpoint``.

    Args:
      path: the checkpoint file.
      like: optional template whose structure the loaded parts must match: a ``Checkpoint``, a
        ``FitResult`` or anything with ``params`` / ``opt_state`` / ``history`` attributes (parts
        that are None in ``like`` are not checked). Leaves are then restored into the template's
        pytree structure (so custom pytree classes in ``like`` come back as themselves) and shapes
        and dtypes are checked.

    Returns:
      ``Checkpoint(params, opt_state, history, step, metadata)`` with NumPy array leaves.

    Raises:
      ValueError: missing, truncated, corrupt or foreign files, and mismatches with ``like``.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"load_checkpoint: no checkpoint file at {str(path)!r}")
    try:
        with np.load(path, allow_pickle=False) as data:
            files = set(data.files)
            if _HEADER_KEY not in files:
                raise ValueError(f"load_checkpoint: {str(path)!r} is not a maxent-jax checkpoint (no header)")
            header = json.loads(bytes(data[_HEADER_KEY]).decode("utf-8"))
            if header.get("format") != _FORMAT:
                raise ValueError(f"load_checkpoint: {str(path)!r} is not a maxent-jax checkpoint")
            if header.get("version") != _VERSION:
                raise ValueError(
                    f"load_checkpoint: {str(path)!r} has format version "
                    f"{header.get('version')}, this library reads {_VERSION}"
                )
            n = int(header["num_leaves"])
            leaves = [data[f"leaf_{i}"] for i in range(n)]
    except ValueError:
        raise
    except (zipfile.BadZipFile, OSError, KeyError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"load_checkpoint: {str(path)!r} is truncated or corrupt ({type(e).__name__}: {e})") from None
    if _digest(leaves) != header["sha256"]:
        raise ValueError(f"load_checkpoint: {str(path)!r} is corrupt (SHA-256 mismatch)")

    parts = {}
    for name in _PARTS:
        spec = header["structure"][name]
        parts[name] = _decode(spec, leaves, name)
        template = getattr(like, name, None) if like is not None else None
        if template is not None:
            parts[name] = _restore_like(parts[name], template, name, path)
    return Checkpoint(
        params=parts["params"],
        opt_state=parts["opt_state"],
        history=parts["history"],
        step=header.get("step"),
        metadata=header.get("metadata") or {},
    )


def _restore_like(loaded: Any, template: Any, name: str, path: pathlib.Path) -> Any:
    got, _ = jax.tree_util.tree_flatten(loaded)
    want, treedef = jax.tree_util.tree_flatten(template)
    if len(got) != len(want):
        raise ValueError(
            f"load_checkpoint: {name} in {str(path)!r} has {len(got)} leaves, the template has {len(want)}"
        )
    out = []
    for i, (g, w) in enumerate(zip(got, want)):
        g = np.asarray(g)
        w_shape, w_dtype = np.shape(w), np.asarray(jax.device_get(w)).dtype
        if g.shape != w_shape:
            raise ValueError(
                f"load_checkpoint: {name} leaf {i} has shape {g.shape} in {str(path)!r}, the template has {w_shape}"
            )
        if g.dtype != w_dtype:
            raise ValueError(
                f"load_checkpoint: {name} leaf {i} has dtype {g.dtype} in {str(path)!r}, the template has {w_dtype}"
            )
        out.append(g)
    return jax.tree_util.tree_unflatten(treedef, out)


def _concat_history(a: Any, b: Any) -> Any:
    if a is None:
        return b
    if b is None:
        return a
    return jax.tree_util.tree_map(lambda x, y: np.concatenate([np.asarray(x), np.asarray(y)]), a, b)


def fit_with_checkpoints(
    mdp,
    demos,
    *,
    path: PathLike,
    steps: int,
    chunk_steps: int = 50,
    fit: Optional[Callable] = None,
    progress: bool = False,
    metadata: Optional[dict] = None,
    **fit_kwargs,
):
    """``maxent_jax.fit`` in chunks of ``chunk_steps``, checkpointing to ``path`` after each chunk.

    When ``path`` already holds a checkpoint, training resumes from it (its params, optimizer state
    and history) and only the remaining ``steps - step`` steps run. A run interrupted at any point
    and restarted with the same arguments returns the same ``FitResult`` as an uninterrupted
    ``fit(mdp, demos, steps=steps, **fit_kwargs)`` (up to float round-off of chunked compilation).

    Args:
      mdp, demos: as for ``maxent_jax.fit``.
      path: checkpoint file.
      steps: total optimisation steps.
      chunk_steps: steps per compiled chunk (and per save). Chunks of one size compile once.
      fit: the fit function (defaults to ``maxent_jax.fit``).
      progress: show a tqdm bar over chunks.
      metadata: stored in the checkpoint; a checkpoint whose metadata differs raises ValueError.
      **fit_kwargs: forwarded to ``fit`` (horizon, learning_rate, optimizer, ...). ``params`` is
        used only when no checkpoint exists yet.

    Returns:
      The ``FitResult`` of the whole run, with ``history`` covering all ``steps`` steps.
    """
    if fit is None:
        from maxent_jax import fit as fit
    for name, v in (("steps", steps), ("chunk_steps", chunk_steps)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"fit_with_checkpoints: {name} must be a positive int, got {v!r}")
    if "opt_state" in fit_kwargs:
        raise ValueError("fit_with_checkpoints: opt_state comes from the checkpoint; do not pass it")
    if fit_kwargs.get("restarts") is not None:
        raise ValueError(
            "fit_with_checkpoints: restarts= cannot be resumed chunk by chunk; run "
            "fit(..., restarts=K) first, then checkpoint the best start with params="
        )
    metadata = dict(metadata or {})
    params = fit_kwargs.pop("params", None)
    opt_state, history, done = None, None, 0
    path = pathlib.Path(path)
    if path.exists():
        ck = load_checkpoint(path)
        if ck.metadata != json.loads(json.dumps(metadata)):
            raise ValueError(
                f"fit_with_checkpoints: {str(path)!r} was written with metadata {ck.metadata}, this run has {metadata}"
            )
        params, opt_state, history, done = ck.params, ck.opt_state, ck.history, ck.step or 0
        if done > steps:
            raise ValueError(f"fit_with_checkpoints: {str(path)!r} already has {done} steps, more than steps={steps}")
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=done, desc="fit", unit="step")
    result = None
    try:
        while done < steps or result is None:
            n = min(chunk_steps, steps - done)
            if n == 0:  # complete checkpoint: rebuild the result with a zero-cost evaluation
                return _finished_result(mdp, params, opt_state, history, fit_kwargs)
            result = fit(mdp, demos, steps=n, params=params, opt_state=opt_state, **fit_kwargs)
            params, opt_state = result.params, result.opt_state
            history = _concat_history(history, jax.device_get(result.history))
            done += n
            save_checkpoint(path, params=params, opt_state=opt_state, history=history, step=done, metadata=metadata)
            if bar is not None:
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    return result._replace(history=history) if hasattr(result, "_replace") else result


def _finished_result(mdp, params, opt_state, history, fit_kwargs):
    """FitResult for a checkpoint that already holds every step (no further optimisation)."""
    import maxent_jax as mj

    model = fit_kwargs.get("reward_model")
    if model is None:
        model = mj.linear_reward()
    apply = model.apply if isinstance(model, mj.RewardModel) else model
    params = jax.tree_util.tree_map(jax.numpy.asarray, params)
    return mj.FitResult(params=params, reward=apply(params, mdp.features), history=history, opt_state=opt_state)
