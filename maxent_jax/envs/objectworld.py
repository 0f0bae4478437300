"""Objectworld (Levine, Popović & Koltun 2011, "Nonlinear IRL with Gaussian Processes").

An ``N x N`` grid; five actions (right, up, left, down, stay). An action moves as intended with
probability ``determinism`` (0.7: "each action has a 30% chance of moving in a different random
direction") and otherwise as one of the four other actions, uniformly; moves off the grid stay in
place. ``num_objects`` objects sit on distinct random cells, each with an outer and an inner
colour drawn uniformly from ``num_colours`` colours.

True reward (Levine et al. 2011): +1 in cells within distance 3 of an object of outer colour 0
and within distance 2 of outer colour 1; -1 in cells within distance 3 of outer colour 0 only; 0
elsewhere. Inner colours and the other outer colours are distractors. Distances are Euclidean and
"within distance d" is ``< d``, as in the paper authors' code, so the reward is a function of the
discrete features below.

Features (both from the paper): ``"continuous"``: the Euclidean distance to the nearest object of
each outer and each inner colour (``2 C`` columns; the grid diagonal when a colour is absent);
``"discrete"``: indicators "an object of outer (inner) colour c lies at distance < d" for
d = 1..N-1 (``2 C (N - 1)`` columns).

All arrays are NumPy; ``to_mdp`` gives a :class:`maxent_jax.SparseMDP` (5 successors per
state-action) or a :class:`maxent_jax.TabularMDP`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from maxent_jax.envs._checks import check_int, check_prob

__all__ = [
    "MOVES",
    "GridWorldMDP",
    "dense_transitions",
    "grid_successors",
    "objectworld",
    "objectworld_from_objects",
]

#: (dx, dy) of the five actions: right, up, left, down, stay.
MOVES = ((1, 0), (0, 1), (-1, 0), (0, -1), (0, 0))


def grid_successors(size: int, determinism: float):
    """Sparse dynamics of the 5-action grid: successors int ``[S, 5, 5]``, probabilities
    ``[S, 5, 5]`` (state index ``s = y * size + x``)."""
    size = check_int("size", size, 1)
    determinism = check_prob("determinism", determinism)
    S = size * size
    xs, ys = np.arange(S) % size, np.arange(S) // size
    dest = np.empty((S, 5), np.int32)
    for m, (dx, dy) in enumerate(MOVES):
        nx, ny = xs + dx, ys + dy
        inside = (nx >= 0) & (nx < size) & (ny >= 0) & (ny < size)
        dest[:, m] = np.where(inside, ny * size + nx, np.arange(S))
    succ = np.broadcast_to(dest[:, None, :], (S, 5, 5)).astype(np.int32).copy()
    prob = np.full((5, 5), (1.0 - determinism) / 4.0)
    np.fill_diagonal(prob, determinism)
    prob = np.broadcast_to(prob[None], (S, 5, 5)).copy()
    return succ, prob


def dense_transitions(successors, probabilities) -> np.ndarray:
    """``[S, A, S]`` transition tensor from sparse successors (duplicates add up)."""
    S, A, B = successors.shape
    P = np.zeros((S, A, S))
    np.add.at(P, (np.arange(S)[:, None, None], np.arange(A)[None, :, None], successors), probabilities)
    return P


class GridWorldMDP(NamedTuple):
    """A benchmark grid as NumPy arrays (``S = size**2`` states, 5 actions, ``K`` features).

    Attributes:
      successors: int ``[S, 5, 5]``; probabilities: ``[S, 5, 5]`` (sparse dynamics).
      initial: ``[S]`` uniform start distribution.
      features: ``[S, K]``.
      reward: ``[S]`` the true reward.
      size: grid side.
      info: dict of world details (objects, colours, ...).
    """

    successors: np.ndarray
    probabilities: np.ndarray
    initial: np.ndarray
    features: np.ndarray
    reward: np.ndarray
    size: int
    info: dict

    @property
    def num_states(self) -> int:
        return int(self.successors.shape[0])

    @property
    def transitions(self) -> np.ndarray:
        """Dense ``[S, 5, S]``."""
        return dense_transitions(self.successors, self.probabilities)

    def to_mdp(self, *, sparse: bool = True, features=None, dtype=None):
        """:class:`maxent_jax.SparseMDP` (default) or :class:`maxent_jax.TabularMDP`, with
        ``features`` (default: this world's) as state features."""
        import jax.numpy as jnp

        from maxent_jax import SparseMDP, TabularMDP

        if dtype is None:
            dtype = jnp.asarray(0.0).dtype
        f = self.features if features is None else features
        f = jnp.asarray(f, dtype)
        if sparse:
            return SparseMDP(
                successors=jnp.asarray(self.successors),
                probabilities=jnp.asarray(self.probabilities, dtype),
                initial=jnp.asarray(self.initial, dtype),
                features=f,
            )
        return TabularMDP(
            transitions=jnp.asarray(self.transitions, dtype), initial=jnp.asarray(self.initial, dtype), features=f
        )


def objectworld(
    size: int = 32,
    *,
    num_objects: int = 50,
    num_colours: int = 2,
    determinism: float = 0.7,
    feature_type: str = "discrete",
    seed: int = 0,
) -> GridWorldMDP:
    """Build an objectworld.

    Args:
      size: grid side N (Levine et al. use 32).
      num_objects: objects placed on distinct random cells.
      num_colours: colours C (>= 2; colours 0 and 1 of the outer colour define the reward).
      determinism: probability an action moves as intended (0.7).
      feature_type: ``"discrete"`` (``[S, 2 C (N - 1)]``) or ``"continuous"`` (``[S, 2 C]``).
      seed: NumPy seed for object positions and colours.

    Returns:
      :class:`GridWorldMDP`; ``info`` holds ``objects`` (int ``[M, 4]``: x, y, outer, inner),
      ``outer_distance`` and ``inner_distance`` (``[S, C]``), ``num_colours``.
    """
    size = check_int("objectworld: size", size, 2)
    num_objects = check_int("objectworld: num_objects", num_objects, 1)
    num_colours = check_int("objectworld: num_colours", num_colours, 2)
    if num_objects > size * size:
        raise ValueError(f"objectworld: num_objects ({num_objects}) exceeds the {size * size} cells")
    if feature_type not in ("discrete", "continuous"):
        raise ValueError(f"objectworld: feature_type must be 'discrete' or 'continuous', got {feature_type!r}")
    succ, prob = grid_successors(size, determinism)
    rng = np.random.default_rng(seed)
    cells = rng.choice(size * size, size=num_objects, replace=False)
    outer = rng.integers(0, num_colours, size=num_objects)
    inner = rng.integers(0, num_colours, size=num_objects)
    objects = np.stack([cells % size, cells // size, outer, inner], axis=1).astype(np.int64)
    return objectworld_from_objects(
        size,
        objects,
        num_colours=num_colours,
        determinism=determinism,
        feature_type=feature_type,
        _dynamics=(succ, prob),
    )


def objectworld_from_objects(
    size: int,
    objects,
    *,
    num_colours: int = 2,
    determinism: float = 0.7,
    feature_type: str = "discrete",
    _dynamics=None,
) -> GridWorldMDP:
    """Objectworld with given objects: int ``[M, 4]`` rows ``(x, y, outer colour, inner colour)``."""
    size = check_int("objectworld: size", size, 2)
    num_colours = check_int("objectworld: num_colours", num_colours, 2)
    objects = np.asarray(objects)
    if objects.ndim != 2 or objects.shape[1] != 4 or objects.shape[0] < 1:
        raise ValueError(f"objectworld: objects must be [M, 4] (x, y, outer, inner) with M >= 1, got {objects.shape}")
    if not np.issubdtype(objects.dtype, np.integer):
        raise ValueError("objectworld: objects must be integers")
    if (objects[:, :2] < 0).any() or (objects[:, :2] >= size).any():
        raise ValueError(f"objectworld: object positions must lie in [0, {size})")
    if (objects[:, 2:] < 0).any() or (objects[:, 2:] >= num_colours).any():
        raise ValueError(f"objectworld: object colours must lie in [0, {num_colours})")
    if len({(int(x), int(y)) for x, y in objects[:, :2]}) != len(objects):
        raise ValueError("objectworld: two objects share a cell")
    succ, prob = _dynamics if _dynamics is not None else grid_successors(size, determinism)
    S = size * size
    xs, ys = np.arange(S) % size, np.arange(S) // size
    d = np.hypot(xs[:, None] - objects[None, :, 0], ys[:, None] - objects[None, :, 1])  # [S, M]
    far = np.sqrt(2.0) * size
    outer_d = np.stack([np.where(objects[:, 2] == c, d, np.inf).min(1) for c in range(num_colours)], 1)
    inner_d = np.stack([np.where(objects[:, 3] == c, d, np.inf).min(1) for c in range(num_colours)], 1)
    outer_d = np.where(np.isfinite(outer_d), outer_d, far)
    inner_d = np.where(np.isfinite(inner_d), inner_d, far)
    near0 = outer_d[:, 0] < 3
    near1 = outer_d[:, 1] < 2
    reward = np.where(near0 & near1, 1.0, np.where(near0, -1.0, 0.0))
    if feature_type == "continuous":
        features = np.concatenate([outer_d, inner_d], axis=1)
    elif feature_type == "discrete":
        ds = np.arange(1, size)
        features = np.concatenate(
            [(outer_d[:, :, None] < ds).reshape(S, -1), (inner_d[:, :, None] < ds).reshape(S, -1)], axis=1
        ).astype(np.float64)
    else:
        raise ValueError(f"objectworld: feature_type must be 'discrete' or 'continuous', got {feature_type!r}")
    return GridWorldMDP(
        successors=succ,
        probabilities=prob,
        initial=np.full(S, 1.0 / S),
        features=features,
        reward=reward,
        size=size,
        info={
            "objects": objects,
            "outer_distance": outer_d,
            "inner_distance": inner_d,
            "num_colours": num_colours,
            "feature_type": feature_type,
        },
    )
