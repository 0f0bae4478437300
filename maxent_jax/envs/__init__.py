"""Environments that build maxent_jax MDPs."""

from maxent_jax.envs.gridworld import gridworld

__all__ = ["gridworld"]
