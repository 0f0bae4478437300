"""Binaryworld (Wulfmeier, Ondrúška & Posner 2016, "Maximum Entropy Deep IRL").

The objectworld grid and dynamics (:mod:`maxent_jax.envs.objectworld`: 5 actions, an action
moves as intended with probability ``determinism``), but every cell is blue or red with
probability 0.5. The features of a state are the 9 colours of its 3 x 3 neighbourhood (1 = blue;
cells outside the grid are not blue), row by row. True reward: +1 when exactly 4 of the 9 cells
are blue, -1 when exactly 5 are, 0 otherwise - a reward no linear function of the features can
express, which is why the paper uses it to compare deep and linear reward models.
"""

from __future__ import annotations

import numpy as np

from maxent_jax.envs._checks import check_int
from maxent_jax.envs.objectworld import GridWorldMDP, grid_successors

__all__ = ["binaryworld", "binaryworld_from_grid"]


def binaryworld(size: int = 32, *, determinism: float = 0.7, p_blue: float = 0.5, seed: int = 0) -> GridWorldMDP:
    """Build a random binaryworld (``seed`` draws the colours)."""
    size = check_int("binaryworld: size", size, 2)
    if not isinstance(p_blue, (int, float)) or not 0.0 <= float(p_blue) <= 1.0:
        raise ValueError(f"binaryworld: p_blue must be a probability in [0, 1], got {p_blue!r}")
    rng = np.random.default_rng(seed)
    blue = rng.random((size, size)) < p_blue
    return binaryworld_from_grid(blue, determinism=determinism)


def binaryworld_from_grid(blue, *, determinism: float = 0.7) -> GridWorldMDP:
    """Binaryworld from a bool ``[N, N]`` grid, ``blue[y, x]``."""
    blue = np.asarray(blue)
    if blue.ndim != 2 or blue.shape[0] != blue.shape[1] or blue.shape[0] < 2:
        raise ValueError(f"binaryworld: the colour grid must be square [N, N] with N >= 2, got {blue.shape}")
    if blue.dtype != bool:
        if not np.isin(blue, (0, 1)).all():
            raise ValueError("binaryworld: the colour grid must hold booleans or 0/1")
        blue = blue.astype(bool)
    size = blue.shape[0]
    succ, prob = grid_successors(size, determinism)
    padded = np.pad(blue, 1, constant_values=False)
    cols = [padded[1 + dy : 1 + dy + size, 1 + dx : 1 + dx + size] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    features = np.stack(cols, axis=-1).reshape(size * size, 9).astype(np.float64)
    count = features.sum(1)
    reward = np.where(count == 4, 1.0, np.where(count == 5, -1.0, 0.0))
    S = size * size
    return GridWorldMDP(
        successors=succ,
        probabilities=prob,
        initial=np.full(S, 1.0 / S),
        features=features,
        reward=reward,
        size=size,
        info={"blue": blue},
    )
