"""A slippery gridworld: the default MDP of the quick start and of the recovery tests."""

from __future__ import annotations

from typing import Optional

import numpy as np

from maxent_jax.mdp import TabularMDP

__all__ = ["MOVES", "grid_coordinates", "gridworld"]

# up, right, down, left
MOVES = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)])


def gridworld(
    height: int,
    width: Optional[int] = None,
    *,
    slip: float = 0.0,
    features=None,
    initial=None,
    terminal=None,
) -> TabularMDP:
    """A ``height × width`` grid with actions up, right, down, left; state s = row * width + col.

    With probability ``1 - slip`` the agent moves as chosen, otherwise in one of the other three
    directions uniformly; moves into a wall leave it in place.

    Args:
      features: ``[S, K]`` / ``[S, A, K]`` (default: one-hot state features ``[S, S]``).
      initial: ``[S]`` (default: uniform).
      terminal: bool ``[S]`` (default: none).
    """
    width = height if width is None else width
    if height < 1 or width < 1:
        raise ValueError(f"grid size must be positive, got {height} x {width}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must lie in [0, 1], got {slip}")
    S, A = height * width, 4
    rows, cols = np.divmod(np.arange(S), width)
    P = np.zeros((S, A, S))
    for a in range(A):
        for b in range(A):
            p = 1.0 - slip if a == b else slip / 3.0
            if p == 0.0:
                continue
            r = np.clip(rows + MOVES[b, 0], 0, height - 1)
            c = np.clip(cols + MOVES[b, 1], 0, width - 1)
            np.add.at(P, (np.arange(S), a, r * width + c), p)
    if features is None:
        features = np.eye(S)
    if initial is None:
        initial = np.full(S, 1.0 / S)
    return TabularMDP(P, initial, features=features, terminal=terminal)


def grid_coordinates(height: int, width: Optional[int] = None) -> np.ndarray:
    """``[S, 2]`` (row, col) of each state."""
    width = height if width is None else width
    return np.stack(np.divmod(np.arange(height * width), width), axis=-1)
