"""maxent-jax: differentiable Maximum Entropy and Maximum Causal Entropy IRL in JAX."""

from maxent_jax import batched
from maxent_jax._inference import standard_errors
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.likelihood import log_likelihood, trajectory_log_probs
from maxent_jax.mdp import SparseMDP, TabularMDP
from maxent_jax.metrics import expected_value_difference, policy_evaluation
from maxent_jax.planning import (
    ConvergenceWarning,
    SoftValues,
    Values,
    soft_value_iteration,
    value_iteration,
)
from maxent_jax.rewards import RewardModel, linear_reward, mlp_reward
from maxent_jax.sampling import sample_demonstrations
from maxent_jax.train import (
    FitResult,
    History,
    Restarts,
    RestartsWarning,
    demonstration_occupancy,
    fit,
    loss_and_grad,
)
from maxent_jax.visitation import (
    discounted_occupancy,
    discounted_state_action_occupancy,
    feature_expectations,
    state_action_visitation,
    state_visitation,
)

__version__ = "0.1.0"

__all__ = [
    "ConvergenceWarning",
    "Demonstrations",
    "FitResult",
    "History",
    "Restarts",
    "RestartsWarning",
    "RewardModel",
    "SoftValues",
    "SparseMDP",
    "TabularMDP",
    "Values",
    "batched",
    "demonstration_occupancy",
    "discounted_occupancy",
    "discounted_state_action_occupancy",
    "expected_value_difference",
    "feature_expectations",
    "fit",
    "linear_reward",
    "log_likelihood",
    "loss_and_grad",
    "mlp_reward",
    "policy_evaluation",
    "sample_demonstrations",
    "soft_value_iteration",
    "standard_errors",
    "state_action_visitation",
    "state_visitation",
    "trajectory_log_probs",
    "value_iteration",
]
