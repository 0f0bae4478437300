"""What ``fit``, ``loss_and_grad``, ``standard_errors`` and ``sweep`` share before their compiled
loops: the checks and defaults of the MDP's features, the reward model, its initial parameters
and the demonstrations (or an occupancy measure in their place), and the demonstrations'
discounted counts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _validation as V
from maxent_jax._likelihood_core import prepare
from maxent_jax._linear import linear_apply, linear_bias_apply, linear_bias_inert_apply
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.likelihood import check_likelihood_options, goal_groups
from maxent_jax.planning import check_goal_boundary
from maxent_jax.rewards import RewardModel, linear_reward

GRADIENTS = ("likelihood", "feature_matching")


def empirical_sa(mdp, demos: Demonstrations, horizon, discount):
    """Empirical discounted state-action counts per trajectory, Σ_{t < length} γ^t ``[S, A]``."""
    S, A = mdp.num_states, mdp.num_actions
    w_t = jnp.asarray(discount, V.float_dtype()) ** jnp.arange(demos.horizon)
    w = jnp.where(demos.step_mask, w_t[None, :], 0.0).astype(V.float_dtype())
    counts = jnp.zeros((S, A), w.dtype).at[demos.states[:, :-1], demos.actions].add(w)
    return counts / demos.num_trajectories


def empirical_s(mdp, demos: Demonstrations, horizon, discount):
    """Empirical discounted state counts per trajectory ``[S]`` in imitation's convention: every
    state of the trajectory, t = 0..length, weighted γ^t; with a finite horizon a trajectory that
    ended in a terminal state keeps counting it up to row T (terminal states absorb, as in the
    model's ``state_visitation``), so full or absorbed trajectories count T + 1 rows."""
    dtype = V.float_dtype()
    T = demos.horizon
    t = jnp.arange(T + 1)
    w_t = jnp.asarray(discount, dtype) ** t
    real = t[None, :] <= demos.lengths[:, None]
    if horizon is not None:
        last = jnp.take_along_axis(demos.states, demos.lengths[:, None], axis=1)[:, 0]
        real = real | mdp.terminal_mask[last][:, None]
        states = jnp.where(t[None, :] <= demos.lengths[:, None], demos.states, last[:, None])
    else:
        states = demos.states
    w = jnp.where(real, w_t[None, :], 0.0).astype(dtype)
    counts = jnp.zeros(mdp.num_states, dtype).at[states].add(w)
    return counts / demos.num_trajectories


def checked_features(mdp):
    """The MDP with finite floating features (integer / boolean ones cast to the float dtype)."""
    f = mdp.features
    if f is None or not V.is_concrete(f):
        return mdp
    V.check_features(f, "mdp.features")
    if not jnp.issubdtype(f.dtype, jnp.floating):
        mdp = mdp.replace(features=jnp.asarray(f, V.float_dtype()))
    return mdp


def checked_params(params, reward_model: RewardModel, mdp):
    """Initial parameters as inexact arrays, finite, and of a shape the reward model accepts."""

    def as_param(x):
        x = x if isinstance(x, jax.core.Tracer) else jnp.asarray(x)
        return x if jnp.issubdtype(x.dtype, jnp.inexact) else x.astype(V.float_dtype())

    linear = reward_model.apply is linear_apply
    if linear and isinstance(params, (list, tuple)) and V.is_concrete(params):
        params = V.as_float(params, "params")  # a list of K numbers is the [K] vector
    params = jax.tree_util.tree_map(as_param, params)
    if not V.is_concrete(params):
        return params
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        V.check_finite(leaf, f"params{jax.tree_util.keystr(path)}", ("index",) * leaf.ndim)
    f = mdp.features
    if f is None:
        return params
    S, A = mdp.num_states, mdp.num_actions
    if linear:
        shape = tuple(np.shape(params)) if not isinstance(params, (list, tuple, dict)) else None
        if shape != (f.shape[-1],):
            got = shape if shape is not None else jax.tree_util.tree_map(np.shape, params)
            raise ValueError(
                f"params of linear_reward() must have shape [K] = ({f.shape[-1]},) "
                f"for features of shape {tuple(f.shape)}, got {got}"
            )
        return params
    try:
        out = jax.eval_shape(reward_model.apply, params, f)
    except Exception as err:  # a shape or dtype error inside the user's model
        shapes = jax.tree_util.tree_map(np.shape, params)
        raise ValueError(
            f"params (shapes {shapes}) do not fit the reward model on features of "
            f"shape {tuple(f.shape)}: {type(err).__name__}: {err}"
        ) from None
    if tuple(out.shape) not in ((S,), (S, A)):
        raise ValueError(
            f"the reward model maps params and features {tuple(f.shape)} to shape "
            f"{tuple(out.shape)}; it must give [S] = ({S},) or [S, A] = ({S}, {A})"
        )
    return params


def as_target(mdp, occupancy, *, horizon, discount, gradient):
    """Check an occupancy measure given in place of demonstrations; returns ``(target, kind)``.

    Accepted: ``[S]`` (state, imitation's T + 1 rows), ``[S, A]`` (state-action, T decisions),
    and with a finite horizon the time-indexed ``[T + 1, S]`` (imitation's ``D``) or ``[T, S, A]``,
    which are discounted (γ^t) and summed here.
    """
    if gradient != "feature_matching":
        raise ValueError(
            'an occupancy measure in place of Demonstrations needs gradient="feature_matching" '
            "(the likelihood needs trajectories)"
        )
    S, A = mdp.num_states, mdp.num_actions
    if not V.is_concrete(occupancy):
        raise ValueError("the occupancy measure must be a concrete array (call fit outside jit)")
    occ = V.as_float(occupancy, "occupancy")
    shapes = {(S,): "state", (S, A): "state_action"}
    if horizon is not None:
        shapes.setdefault((horizon + 1, S), "state_t")
        shapes.setdefault((horizon, S, A), "state_action_t")
        if (S, A) == (horizon + 1, S):
            raise ValueError(
                f"an occupancy of shape {tuple(occ.shape)} is ambiguous ([S, A] or "
                "[T + 1, S]): sum the time-indexed one over time first"
            )
    kind = shapes.get(tuple(occ.shape))
    if kind is None:
        doc = "[S], [S, A]" + ("" if horizon is None else ", [T + 1, S] or [T, S, A]")
        raise ValueError(
            f"the occupancy measure must have shape {doc} with S={S}, A={A}, T={horizon}; got {tuple(occ.shape)}"
        )
    V.check_finite(
        occ,
        "occupancy",
        ("time", "state", "action")[-occ.ndim :] if kind.endswith("_t") else ("state", "action")[: occ.ndim],
    )
    a = np.asarray(occ)
    if (a < 0).any():
        idx = tuple(int(i) for i in np.argwhere(a < 0)[0])
        raise ValueError(f"the occupancy measure is negative at index {idx}: {a[idx]}")
    if not V.is_concrete(discount):
        raise ValueError("fit with an occupancy measure needs a concrete discount (not under vmap/jit)")
    g = float(np.max(np.asarray(discount)))
    if kind.endswith("_t"):
        a = np.tensordot(g ** np.arange(a.shape[0]), a, axes=1)
        kind = kind[:-2]
    rows = None if horizon is None else (horizon + 1 if kind == "state" else horizon)
    total = 1 / (1 - g) if rows is None else float(np.sum(g ** np.arange(rows)))
    if a.sum() > total * (1 + 1e-5):
        raise ValueError(
            f"the occupancy measure sums to {a.sum():.6g}, more than one trajectory can visit "
            f"({total:.6g} = Σ_t γ^t over {'all' if rows is None else rows} rows for a "
            f"{kind.replace('_', '-')} occupancy): give it per trajectory, discounted by the same γ"
        )
    return jnp.asarray(a, V.float_dtype()), kind


def bias_is_inert(mdp, target, kind, *, horizon, boundary, discount, gradient, goals, receding) -> bool:
    """Whether a constant added to the reward leaves the objective unchanged (concrete inputs
    only; False when unsure): no path stops early (no terminal state, no dead end, the fixed
    boundary, no per-trajectory goal, no RHIP), so every soft-optimal policy and the likelihood
    are unchanged, and for the MCE dual the demonstrated counts have the model's mass (c times
    which is what the shift adds to each side). The dual of a state occupancy ``[S]`` also with
    terminal states and ``boundary="goal"``: it counts an absorbed terminal state at every row it
    sits in (``train._state_form``), so every possible path collects T + 1 rows of reward (1 / (1 - γ)
    discounted) and a shift adds the same to each; not under "shortest_path", whose boundary
    counts the moves of each best path."""
    state_form = kind == "state"
    if goals or receding or (horizon is not None and boundary not in (("fixed", "goal") if state_form else ("fixed",))):
        return False
    if not V.is_concrete(mdp.terminal, mdp.action_mask, target, discount):
        return False
    if not np.asarray(mdp.mask).any(-1).all() or (np.asarray(mdp.terminal_mask).any() and not state_form):
        return False
    if kind == "demos" and gradient == "likelihood":
        return True
    g = float(np.max(np.asarray(discount)))
    if horizon is None:
        if kind == "demos":
            return False  # finite trajectories never have the 1 / (1 - γ) of the model
        return bool(np.isclose(float(np.sum(np.asarray(target, np.float64))), 1 / (1 - g), rtol=1e-5))
    if kind == "demos":
        return bool(np.all(np.asarray(target.lengths) == horizon))
    rows = horizon + 1 if kind == "state" else horizon
    total = float(np.sum(g ** np.arange(rows)))
    return bool(np.isclose(float(np.sum(np.asarray(target, np.float64))), total, rtol=1e-5))


def setup(
    mdp,
    demos,
    *,
    horizon,
    method,
    boundary,
    discount,
    reward_model,
    params,
    gradient,
    key,
    receding=False,
    goal_batch_size="auto",
    checkpoint_every="auto",
    mesh=None,
):
    """The checks and defaults shared by :func:`~maxent_jax.fit`, :func:`~maxent_jax.loss_and_grad`
    and :func:`~maxent_jax.standard_errors`; returns ``(mdp, demos or target, kind, reward_model,
    params, groups, ll_opts)`` (the MDP with float features)."""
    goal_batch_size = check_likelihood_options(method, boundary, horizon, discount, receding, goal_batch_size, mdp)
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
    if reward_model is None:
        reward_model = linear_reward()
    elif not isinstance(reward_model, RewardModel):
        if not callable(reward_model):
            raise ValueError("reward_model must be a RewardModel or a callable reward_fn(params, features)")
        if params is None:
            raise ValueError("a custom reward_fn(params, features) needs initial params=")
        reward_model = RewardModel(None, reward_model)
    if mdp.features is None and params is None:
        raise ValueError("the MDP has no features: give it features=[S, K] or [S, A, K], or pass params=")
    mdp = checked_features(mdp)
    groups = None
    if isinstance(demos, Demonstrations):
        demos, kind = prepare(mdp, demos, horizon, receding), "demos"
        groups = goal_groups(demos)
        if gradient == "feature_matching" and (groups is not None or receding):
            raise ValueError(
                'gradient="feature_matching" supports neither per-trajectory goals nor '
                'receding=True: use gradient="likelihood"'
            )
        if mesh is not None and groups is None:
            raise ValueError("mesh= splits destinations over devices: it needs Demonstrations(goals=)")
    elif not isinstance(demos, (np.ndarray, jax.Array)):
        raise ValueError(
            'demos must be a maxent_jax.Demonstrations (or, with gradient="feature_matching", '
            f"an occupancy measure array), got {type(demos).__name__}"
        )
    else:
        demos, kind = as_target(mdp, demos, horizon=horizon, discount=discount, gradient=gradient)
    if params is None:
        params = reward_model.init(jax.random.PRNGKey(0) if key is None else key, mdp.features)
    params = checked_params(params, reward_model, mdp)
    if kind == "state":
        out = jax.eval_shape(reward_model.apply, params, mdp.features)
        if out.shape != (mdp.num_states,):
            raise ValueError(
                f"a state occupancy [S] needs a state reward [S]; the reward model gives "
                f"shape {tuple(out.shape)}: pass a state-action occupancy [S, A]"
            )
    if reward_model.apply is linear_bias_apply and bias_is_inert(
        mdp,
        demos,
        kind,
        horizon=horizon,
        boundary=boundary,
        discount=discount,
        gradient=gradient,
        goals=groups is not None,
        receding=receding,
    ):
        reward_model = RewardModel(reward_model.init, linear_bias_inert_apply)
    # boundary="goal" needs a goal: the MDP's terminal states, or the trajectories' own goals.
    check_goal_boundary(mdp, boundary, goal=None if groups is None else demos.goals)
    ll_opts = (
        ("receding", receding),
        ("goal_batch_size", goal_batch_size),
        ("checkpoint_every", checkpoint_every),
        ("mesh", mesh),
    )
    return mdp, demos, kind, reward_model, params, groups, ll_opts
