"""Eager input checks at the Python boundary.

Every check runs only on concrete arrays (NumPy or committed JAX arrays). Under ``jit``/``vmap``
the inputs are tracers and the checks are skipped: validate once outside, then transform.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

# Masked actions and unreachable goals get this log-value instead of -inf: logsumexp over a row
# that is entirely -inf returns -inf and its gradient is NaN; a large finite negative keeps both
# finite. |_NEG| * 1e3 still fits in float32, so sums of rewards on top of it cannot overflow.
NEG = -1e30
# Log-values below this are "impossible" and are snapped back to NEG after every backup: without
# the snap, discounting (γ·NEG) or a stochastic mixture (p·NEG) would shrink the penalty until an
# impossible path looked merely unlikely. No real log-value comes near it.
IMPOSSIBLE = -1e24


def float_dtype():
    """float32 by default, float64 when ``jax_enable_x64`` is on."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def is_concrete(*xs) -> bool:
    """True when no leaf of ``xs`` is a tracer (we are outside jit/vmap/grad)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def as_float(x, name: str):
    """Convert to the default float dtype; tracers pass through with a cast."""
    if x is None:
        return None
    if isinstance(x, jax.core.Tracer):
        return x.astype(float_dtype()) if not jnp.issubdtype(x.dtype, jnp.floating) else x
    try:
        arr = np.asarray(x)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"{name} must be an array of numbers: {err}") from None
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return jnp.asarray(arr, dtype=float_dtype())


def as_int(x, name: str):
    if x is None:
        return None
    if isinstance(x, jax.core.Tracer):
        return x
    arr = np.asarray(x)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        if np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    return jnp.asarray(arr, dtype=jnp.int32)


def as_bool(x, name: str):
    if x is None:
        return None
    if isinstance(x, jax.core.Tracer):
        return x
    arr = np.asarray(x)
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number) or not np.all(np.isin(arr, (0, 1))):
            raise ValueError(f"{name} must be boolean (or 0/1), got dtype {arr.dtype}")
        arr = arr.astype(bool)
    return jnp.asarray(arr)


def where_str(index: Sequence[int], axis_names: Sequence[str]) -> str:
    return ", ".join(f"{n} {int(i)}" for n, i in zip(axis_names, index))


def first_bad(bad: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(bad)[0])


def check_finite(x, name: str, axis_names: Sequence[str]) -> None:
    if x is None or not is_concrete(x):
        return
    arr = np.asarray(x)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = first_bad(bad)
        raise ValueError(
            f"{name} has a non-finite value ({arr[idx]}) at {where_str(idx, axis_names)}"
            f" ({int(bad.sum())} non-finite entries in all)"
        )


def check_features(f, name: str = "features") -> None:
    """Finite state features ``[S, K]`` or state-action features ``[S, A, K]`` (concrete only)."""
    if f is not None and is_concrete(f):
        check_finite(f, name, ("state", "action", "feature") if np.ndim(f) == 3 else ("state", "feature"))


def check_ndim(x, name: str, ndims: Sequence[int], shape_doc: str) -> None:
    if np.ndim(x) not in ndims:
        raise ValueError(f"{name} must have shape {shape_doc}, got shape {tuple(np.shape(x))}")


def check_shape(shape: tuple, name: str, expected: tuple, shape_doc: str) -> None:
    shape = tuple(shape)
    if shape != tuple(expected):
        raise ValueError(f"{name} must have shape {shape_doc} = {tuple(expected)}, got {shape}")


def check_distribution(p, name: str, atol: float = 1e-5) -> None:
    if not is_concrete(p):
        return
    arr = np.asarray(p, dtype=np.float64)
    check_finite(arr, name, ("state",))
    if (arr < 0).any():
        (s,) = first_bad(arr < 0)
        raise ValueError(f"{name} has a negative probability ({arr[s]}) at state {s}")
    total = arr.sum()
    if abs(total - 1.0) > atol:
        raise ValueError(f"{name} must sum to 1, sums to {total:.8g}")


@jax.jit
def policy_is_suspect(policy, mask, terminal, atol=1e-4):
    """One fused pass on the device: True when :func:`check_policy_rows` or a finiteness check
    could fail. The host-side checks (which copy the policy and locate the first bad entry) then
    run only on a policy that needs a message, not on every call."""
    live = ~terminal
    rows = jnp.sum(policy, axis=-1)
    return (
        ~jnp.all(jnp.isfinite(policy))
        | jnp.any(policy < 0)
        | jnp.any(live & (jnp.abs(rows - 1.0) > atol))
        | jnp.any(live[:, None] & ~mask & (policy > atol))
    )


def policy_needs_a_look(policy, mask, terminal) -> bool:
    """:func:`policy_is_suspect` as a Python bool. While a jit traces the caller (a concrete
    policy closed over by a jitted function) the flag is a tracer: then only the finiteness check
    runs, as before these checks existed."""
    flag = policy_is_suspect(policy, mask, terminal)
    if not is_concrete(flag):
        check_finite(policy, "policy", ("time", "state", "action")[-np.ndim(policy) :])
        return False
    return bool(flag)


def check_policy_rows(policy, mask, terminal, axis_names: Sequence[str], atol: float = 1e-4) -> None:
    """A policy ``[..., S, A]`` must be a distribution over the valid actions at every
    non-terminal state: no negative entry, rows summing to 1 (within ``atol``), no mass on a
    masked action. Rows where ``terminal`` is True (terminal states, dead ends: the forward pass
    reads no distribution there) are not checked."""
    if not is_concrete(policy):
        return
    arr = np.asarray(policy)
    neg = arr < 0
    if neg.any():
        idx = first_bad(neg)
        raise ValueError(f"policy has a negative probability ({arr[idx]:.6g}) at {where_str(idx, axis_names)}")
    live = np.broadcast_to(~np.asarray(terminal, bool), arr.shape[:-1])
    sums = arr.sum(-1, dtype=np.float64)
    bad = live & (np.abs(sums - 1.0) > atol)
    if bad.any():
        idx = first_bad(bad)
        raise ValueError(
            f"policy rows must sum to 1 over the actions: the row at "
            f"{where_str(idx, axis_names[:-1])} sums to {sums[idx]:.8g}"
            f" ({int(bad.sum())} such rows in all)"
        )
    masked = live[..., None] & ~np.asarray(mask, bool) & (arr > atol)
    if masked.any():
        idx = first_bad(masked)
        raise ValueError(f"policy puts probability {arr[idx]:.6g} on a masked action at {where_str(idx, axis_names)}")


def np_mask(mdp) -> np.ndarray:
    """The action mask as NumPy (built in NumPy when absent, so it works inside a jit trace)."""
    if mdp.action_mask is None:
        return np.ones((mdp.num_states, mdp.num_actions), bool)
    return np.asarray(mdp.action_mask)


def np_terminal(mdp) -> np.ndarray:
    if mdp.terminal is None:
        return np.zeros(mdp.num_states, bool)
    return np.asarray(mdp.terminal)


def start_distribution(mdp, initial):
    """``initial`` ``[S]`` checked as a distribution over the states (when concrete), or
    ``mdp.initial`` for None."""
    if initial is None:
        return mdp.initial
    d0 = as_float(initial, "initial") if is_concrete(initial) else initial
    if is_concrete(d0):
        check_shape(d0.shape, "initial", (mdp.num_states,), "[S]")
        check_distribution(d0, "initial")
    return d0


def check_policy(mdp, policy, ndim: int, batched: bool = False) -> None:
    """A policy ``[T, S, A]`` (``ndim=3``; ``batched``: also ``[G, T, S, A]``) or ``[S, A]`` for
    ``mdp``: its shape, and when concrete a distribution over the valid actions at every state
    whose row the forward pass reads."""
    S, A = mdp.num_states, mdp.num_actions
    if policy.ndim not in ((ndim, ndim + 1) if batched else (ndim,)) or policy.shape[-2:] != (S, A):
        doc = "[T, S, A]" if ndim == 3 else "[S, A]"
        raise ValueError(f"policy must have shape {doc} with S={S}, A={A}, got {tuple(policy.shape)}")
    if not is_concrete(policy):
        return
    names = ("time", "state", "action")[-ndim:]
    if not is_concrete(mdp.terminal, mdp.action_mask):
        check_finite(policy, "policy", names)
    else:
        # Rows of terminal states and of dead ends (no valid action) are never read as a
        # distribution: the forward pass keeps mass at a terminal state and drops it at a dead end.
        unread = mdp.terminal_mask | ~mdp.mask.any(-1)
        if policy_needs_a_look(policy, mdp.mask, unread):
            check_finite(policy, "policy", names)
            check_policy_rows(policy, np_mask(mdp), np.asarray(unread), names)
