"""Hyperparameter sweeps: a grid of fits as ONE compiled ``vmap``.

``sweep(mdp, demos, horizon=..., learning_rate=[...], l2=[...], temperature=[...], seeds=[...])``
fits every combination of learning rate x L2 x temperature x seed (x MDP, when lists of MDPs and
demonstrations are given) with ``maxent_jax.fit``, vmapped over the flattened grid and compiled
once. It returns a ``SweepResult``: a tidy table (one dict row per grid point; a pandas
``DataFrame`` through ``.table`` / ``.to_frame()`` when pandas is installed), the batched
parameters, rewards and histories, and ``.plot(...)`` to draw a metric against a hyperparameter.

Conventions:

* ``learning_rate`` is Adam's step size (the default optimizer of ``fit``) and ``l2`` the weight
  of ``l2 / 2 * |params|^2``; both are array leaves of ``fit``.
* ``temperature`` tau is the Boltzmann temperature of the demonstrator model: the learned reward
  that plans and scores demonstrations is ``reward_model.apply(params, features) / tau``
  (``SweepResult.reward`` is that scaled reward).
* ``seeds`` give the PRNG key of ``reward_model.init`` (``PRNGKey(seed)``; a linear reward starts
  at zero whatever the seed, an MLP does not).
* Grid order: MDP outermost, then learning rate, L2, temperature, seed (innermost); row ``i`` of
  the table is batch element ``i`` of every batched output.

With ``mesh=`` (see ``maxent_jax.sharding.batch_mesh``) the grid is split across devices with
``shard_map``; the numbers are those of one device. With ``progress=True`` the steps run in
chunks (one compiled chunk, resumed through ``params=``/``opt_state=``) and a tqdm bar moves
between chunks.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any, Literal, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from maxent_jax._fit_loop import chunk_done, chunking, optimizer_key, progress_bar
from maxent_jax._fit_setup import checked_features, checked_params, empirical_sa
from maxent_jax._likelihood_core import prepare
from maxent_jax.train import checked_steps, resolve_optimizer

__all__ = ["sweep", "SweepResult", "GRID_COLUMNS", "METRIC_COLUMNS"]

GRID_COLUMNS = ("mdp", "learning_rate", "l2", "temperature", "seed")
METRIC_COLUMNS = (
    "final_loss",
    "min_loss",
    "final_grad_norm",
    "final_feature_gap",
    "finite",
    "train_log_likelihood",
    "eval_log_likelihood",
    "evd",
)


class SweepResult(NamedTuple):
    """What ``sweep`` returns; batched leaves have a leading ``[B]`` grid axis.

    Attributes:
      rows: list of B dicts: the grid columns (mdp, learning_rate, l2, temperature, seed; no
        learning_rate with ``optimizer=``, which has its own step size) and the
        metrics (final_loss, min_loss, final_grad_norm, final_feature_gap, finite (bool: every
        step's loss, gradient and parameters finite, ``History.finite``; a diverged point is
        False), train_log_likelihood, plus eval_log_likelihood when ``eval_demos`` was given and evd,
        the expected value difference, when ``true_reward`` was given). The last three are NaN
        for a point that is not ``finite``: a diverged fit has no result to score.
      grid: dict column -> ``[B]`` NumPy array (as the rows' grid columns).
      params: learned reward parameters, leaves ``[B, ...]``.
      reward: learned (temperature-scaled) reward, ``[B, S]`` or ``[B, S, A]``.
      history: ``History`` with ``[B, steps]`` leaves.
      opt_state: optimizer states, leaves ``[B, ...]`` (to resume or checkpoint).
    """

    rows: list
    params: Any
    reward: Any
    history: Any
    opt_state: Any
    grid: dict

    @property
    def table(self):
        """The rows as a pandas DataFrame when pandas is installed, else the list of dicts."""
        try:
            import pandas  # noqa: F401
        except ImportError:
            return self.rows
        return self.to_frame()

    def to_frame(self):
        """The rows as a pandas DataFrame (needs pandas)."""
        import pandas as pd

        return pd.DataFrame(self.rows)

    def best(self, metric: str = "final_loss", *, mode: Literal["min", "max"] = "min") -> dict:
        """The row with the smallest (``mode="min"``) or largest (``"max"``) finite ``metric``."""
        if mode not in ("min", "max"):
            raise ValueError(f"best: mode must be 'min' or 'max', got {mode!r}")
        if not self.rows or metric not in self.rows[0]:
            raise ValueError(f"best: no column {metric!r}")
        finite = [r for r in self.rows if math.isfinite(r[metric])]
        if not finite:
            raise ValueError(f"best: {metric} is not finite for any grid point")
        pick = min if mode == "min" else max
        return pick(finite, key=lambda r: r[metric])

    def plot(self, *, x: str = "learning_rate", y: str = "final_loss", hue: Optional[str] = "l2", ax=None, **kwargs):
        """``maxent_jax.plotting.plot_sweep`` of this table; returns the Axes."""
        from maxent_jax.plotting import plot_sweep

        return plot_sweep(self.rows, x=x, y=y, hue=hue, ax=ax, **kwargs)


def _values(x, name: str, *, positive: bool = False, nonneg: bool = False) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"sweep: {name} must be a number or a non-empty 1-D sequence, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"sweep: {name} has NaN or infinite values: {arr.tolist()}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"sweep: {name} must be > 0, got {arr.tolist()}")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"sweep: {name} must be >= 0, got {arr.tolist()}")
    return arr


def _seeds(seeds) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(seeds))
    if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
        raise ValueError(f"sweep: seeds must be an int or a non-empty 1-D sequence of ints, got {seeds!r}")
    if np.any(arr < 0) or np.any(arr >= 2**32):
        raise ValueError(f"sweep: seeds must lie in [0, 2**32), got {arr.tolist()}")
    return arr.astype(np.uint32)


def _stack(items: Sequence[Any], what: str):
    trees = [jax.tree_util.tree_structure(t) for t in items]
    if any(t != trees[0] for t in trees):
        raise ValueError(f"sweep: the {what}s do not share one structure (same fields set / None)")
    shapes = [[np.shape(x) for x in jax.tree_util.tree_leaves(t)] for t in items]
    for i, s in enumerate(shapes):
        if s != shapes[0]:
            raise ValueError(
                f"sweep: {what} {i} has array shapes {s}, {what} 0 has {shapes[0]}; "
                f"a sweep over several {what}s needs one shape"
            )
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


def _model_and_params(reward_model, params, mdp):
    """``fit``'s reward models: None (linear), a ``RewardModel``, or a plain
    ``reward_fn(params, features)`` with ``params``; initial params checked as ``fit`` checks
    them. Returns ``(RewardModel, params or None)``."""
    import maxent_jax as mj

    if reward_model is None:
        reward_model = mj.linear_reward()
    elif not isinstance(reward_model, mj.RewardModel):
        if not callable(reward_model):
            raise ValueError("sweep: reward_model must be a RewardModel or a callable reward_fn(params, features)")
        if params is None:
            raise ValueError("sweep: a plain reward_fn(params, features) needs initial params=")
        reward_model = mj.RewardModel(None, reward_model)
    if params is not None:
        params = checked_params(params, reward_model, checked_features(mdp))
    return reward_model, params


def _chunk_size(steps: int, chunk_steps: Optional[int], progress: bool) -> int:
    if chunk_steps is not None:
        if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, int) or chunk_steps < 1:
            raise ValueError(f"sweep: chunk_steps must be a positive int, got {chunk_steps!r}")
        if steps % chunk_steps:
            raise ValueError(f"sweep: chunk_steps={chunk_steps} must divide steps={steps}")
        return chunk_steps
    return chunking(steps, progress)


def sweep(
    mdp,
    demos,
    *,
    horizon: Optional[int],
    learning_rate=0.05,
    l2=0.0,
    temperature=1.0,
    seeds=0,
    steps: int = 200,
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    discount=1.0,
    reward_model=None,
    params=None,
    optimizer: optax.GradientTransformation | Literal["adam", "lbfgs"] | None = None,
    gradient: Literal["likelihood", "feature_matching"] = "likelihood",
    true_reward=None,
    eval_demos=None,
    mesh=None,
    chunk_steps: Optional[int] = None,
    progress: bool = False,
) -> SweepResult:
    """Fit the full grid learning_rate x l2 x temperature x seeds (x MDPs) as one compiled vmap.

    Args:
      mdp: a ``TabularMDP`` / ``SparseMDP``, or a list of MDPs of one shape (an MDP axis).
      demos: ``Demonstrations`` for ``mdp`` (or a list, one per MDP; one N for all, horizons
        padded to ``horizon``).
      horizon, method, boundary, discount, gradient, steps: as for ``maxent_jax.fit`` (shared).
      learning_rate: Adam step size(s) (> 0); with ``optimizer`` a single value (unused).
      l2: L2 weight(s) (>= 0).
      temperature: demonstrator temperature(s) tau (> 0); the reward used is ``apply(...) / tau``.
      seeds: int seed(s) of ``reward_model.init``.
      reward_model: as for ``fit``: a ``RewardModel`` (default ``linear_reward()``) or a plain
        ``reward_fn(params, features)`` (then ``params`` is required).
      params: initial parameters shared by every grid point (default ``reward_model.init`` with
        each point's seed); required with a plain ``reward_fn``.
      optimizer: any optax ``GradientTransformation``, or ``"adam"`` / ``"lbfgs"``, as for
        ``fit`` (default Adam at each point's ``learning_rate``); an equal optimizer built anew
        reuses the compiled programs, as in ``fit``.
      true_reward: optional ``[S]`` / ``[S, A]`` true reward (or a list, one per MDP): adds the
        column ``evd`` (``expected_value_difference`` of the learned reward).
      eval_demos: optional held-out ``Demonstrations`` (or a list, one per MDP): adds
        ``eval_log_likelihood``.
      mesh: optional one-axis ``jax.sharding.Mesh`` to split the grid across its devices.
      chunk_steps: run the steps in compiled chunks of this size (must divide ``steps``).
      progress: tqdm bar over chunks (library default off; "compiling…" until the first chunk
        has run, whose time its rate and ETA leave out).

    Returns:
      ``SweepResult`` (rows, params, reward, history, opt_state, grid).

    Raises:
      ValueError: empty or invalid hyperparameter values, MDPs/demonstrations that do not stack,
        and everything ``fit`` rejects (checked eagerly on the first point before compiling).
    """
    import maxent_jax as mj

    steps = checked_steps(steps, "sweep")
    lrs = _values(learning_rate, "learning_rate", positive=True)
    l2s = _values(l2, "l2", nonneg=True)
    temps = _values(temperature, "temperature", positive=True)
    seed_arr = _seeds(seeds)
    chunk = _chunk_size(steps, chunk_steps, progress)

    many = isinstance(mdp, (list, tuple))
    mdps = list(mdp) if many else [mdp]
    if not mdps:
        raise ValueError("sweep: empty list of MDPs")

    def per_mdp(x, name, required):
        if x is None:
            if required:
                raise ValueError(f"sweep: {name} is required")
            return None
        if many:
            if not isinstance(x, (list, tuple)) or len(x) != len(mdps):
                raise ValueError(f"sweep: with {len(mdps)} MDPs, {name} must be a list of {len(mdps)}")
            return list(x)
        if isinstance(x, (list, tuple)) and name != "true_reward":
            raise ValueError(f"sweep: {name} is a list but mdp is a single MDP")
        return [x]

    demos_l = per_mdp(demos, "demos", True)
    eval_l = per_mdp(eval_demos, "eval_demos", False)
    true_l = per_mdp(true_reward, "true_reward", False)
    reward_model, params = _model_and_params(reward_model, params, mdps[0])
    optimizer = resolve_optimizer(optimizer, "sweep")
    if optimizer is not None:
        if lrs.size > 1:
            raise ValueError(
                "sweep: learning_rate is Adam's, the default optimizer's: with "
                "optimizer= give one value (or sweep optimizers in a loop)"
            )

    # Eager checks on concrete inputs, and demonstrations padded to one horizon, before tracing.
    def prepared(m, d, what, i):
        if hasattr(m, "validate"):
            m.validate()
        if not isinstance(d, mj.Demonstrations):
            raise ValueError(f"sweep: {what} {i} must be a maxent_jax.Demonstrations")
        return prepare(m, d, horizon)

    demos_l = [prepared(m, d, "demos", i) for i, (m, d) in enumerate(zip(mdps, demos_l))]
    if any(getattr(d, "goals", None) is not None for d in demos_l + list(eval_l or [])):
        # fit groups trajectories by goal on the host, which a vmapped fit cannot do
        raise ValueError(
            "sweep: Demonstrations(goals=) are not supported (the grid runs fit under "
            "vmap, and grouping trajectories by goal needs concrete goals): call fit "
            "once per grid point"
        )
    if eval_l is not None:
        eval_l = [prepared(m, d, "eval_demos", i) for i, (m, d) in enumerate(zip(mdps, eval_l))]
    if true_l is not None:
        true_l = [mj.planning.reward_to_sa(m, r) for m, r in zip(mdps, true_l)]

    # The flattened grid: MDP outermost, seed innermost.
    combos = list(itertools.product(range(len(mdps)), lrs, l2s, temps, seed_arr))
    grid = {
        "mdp": np.array([c[0] for c in combos], dtype=np.int64),
        "learning_rate": np.array([c[1] for c in combos]),
        "l2": np.array([c[2] for c in combos]),
        "temperature": np.array([c[3] for c in combos]),
        "seed": np.array([c[4] for c in combos], dtype=np.int64),
    }
    B = len(combos)
    dtype = mj._validation.float_dtype()
    hyper = (
        jnp.asarray(grid["learning_rate"], dtype),
        jnp.asarray(grid["l2"], dtype),
        jnp.asarray(grid["temperature"], dtype),
    )
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(grid["seed"], jnp.uint32))

    if many:
        env = (
            _stack(mdps, "MDP"),
            _stack(demos_l, "Demonstrations"),
            None if eval_l is None else _stack(eval_l, "Demonstrations"),
            None if true_l is None else _stack(true_l, "true reward"),
        )
        idx = jnp.asarray(grid["mdp"], jnp.int32)
    else:
        env = (mdps[0], demos_l[0], None if eval_l is None else eval_l[0], None if true_l is None else true_l[0])
        idx = jnp.zeros((B,), jnp.int32)

    # fit's own option checks, eagerly, before the (expensive) batched compile.
    mj.planning.check_options(method, boundary, horizon, discount)
    if gradient not in mj.train.GRADIENTS:
        raise ValueError(f"sweep: gradient must be one of {mj.train.GRADIENTS}, got {gradient!r}")
    for i, m in enumerate(mdps):
        mj.planning.check_goal_boundary(m, boundary)
        if m.features is None:
            raise ValueError(f"sweep: MDP {i} has no features (the reward model needs them)")

    d = np.asarray(discount, dtype=np.float64)
    if d.shape != ():
        raise ValueError(f"sweep: discount must be a scalar, got shape {d.shape}")
    # The discount is compiled in as a constant (a traced discount makes XLA's programs ~2x
    # slower on CPU, measured with benchmarks/sweep.py).
    # an equal optimizer built anew (optax.lbfgs() inline) finds the same compiled programs
    init_fn, chunk_fn, eval_fn = _compiled(
        reward_model, many, horizon, method, boundary, gradient, chunk, mesh, float(d), optimizer_key(optimizer)
    )
    params, opt_state = init_fn(hyper[0], keys, idx, env, params)
    histories = []
    bar = progress_bar(steps, f"sweep ({B} fits)") if progress else None
    try:
        for i in range(steps // chunk):
            params, opt_state, hist = chunk_fn(params, opt_state, hyper[0], hyper[1], hyper[2], idx, env)
            histories.append(hist)
            if bar is not None:
                jax.block_until_ready(hist)
                chunk_done(bar, i, chunk)
    finally:
        if bar is not None:
            bar.close()
    history = jax.tree_util.tree_map(lambda *h: jnp.concatenate(h, axis=1), *histories)
    ev = eval_fn(params, hyper[2], idx, env)

    host = jax.device_get({"history": history, **{k: v for k, v in ev.items() if k != "reward"}})
    if optimizer is not None:  # the given optimizer has its own step size
        del grid["learning_rate"]
    rows = []
    for b in range(B):
        row = {c: (int(grid[c][b]) if c in ("mdp", "seed") else float(grid[c][b])) for c in GRID_COLUMNS if c in grid}
        loss = np.asarray(host["history"].loss[b])
        row["final_loss"] = float(loss[-1])
        row["min_loss"] = float(np.min(loss)) if np.all(np.isfinite(loss)) else float("nan")
        row["final_grad_norm"] = float(host["history"].grad_norm[b][-1])
        row["final_feature_gap"] = float(host["history"].feature_gap[b][-1])
        row["finite"] = bool(np.all(host["history"].finite[b]))
        for k in ("train_log_likelihood", "eval_log_likelihood", "evd"):
            if k in host:
                # a fit that went non-finite on the way has no result to score, whatever its
                # last parameters evaluate to
                row[k] = float(host[k][b]) if row["finite"] else float("nan")
        rows.append(row)
    return SweepResult(rows=rows, params=params, reward=ev["reward"], history=history, opt_state=opt_state, grid=grid)


@functools.lru_cache(maxsize=64)
def _compiled(
    reward_model,
    many: bool,
    horizon,
    method: str,
    boundary: str,
    gradient: str,
    chunk: int,
    mesh,
    discount: float,
    optimizer=None,
):
    """The three batched programs of a sweep configuration (cached: repeated sweeps of one
    configuration and shape do not recompile)."""
    import maxent_jax as mj

    fit_opts = dict(horizon=horizon, method=method, boundary=boundary, gradient=gradient)

    def select(env, i):
        if not many:
            return env
        return jax.tree_util.tree_map(lambda x: x[i], env)

    def scaled(temp):
        base = reward_model
        return mj.RewardModel(base.init, lambda p, f: base.apply(p, f) / temp)

    opt_key, optimizer = optimizer, None if optimizer is None else optimizer.optimizer

    def init_point(lr, key, i, env, params0):
        m = select(env, i)[0]
        params = reward_model.init(key, m.features) if params0 is None else params0
        return params, (optax.adam(lr) if optimizer is None else optimizer).init(params)

    def chunk_point(params, opt_state, lr, l2_, temp, i, env):
        m, d, _, _ = select(env, i)
        res = mj.fit(
            m,
            d,
            reward_model=scaled(temp),
            params=params,
            opt_state=opt_state,
            learning_rate=lr,
            l2=l2_,
            steps=chunk,
            discount=discount,
            optimizer=optimizer,
            implicit=False,
            **fit_opts,
        )  # one chunk of the steps, not an optimum
        return res.params, res.opt_state, res.history

    def eval_point(params, temp, i, env):
        m, d, ed, tr = select(env, i)
        reward = reward_model.apply(params, m.features) / temp
        opts = dict(horizon=horizon, method=method, boundary=boundary, discount=discount)
        out = {"reward": reward, "train_log_likelihood": mj.log_likelihood(m, reward, d, **opts)}
        if ed is not None:
            out["eval_log_likelihood"] = mj.log_likelihood(m, reward, ed, **opts)
        if tr is not None:
            out["evd"] = mj.expected_value_difference(m, tr, reward, horizon=horizon, discount=discount)
        # a non-finite reward scores NaN, whatever the engine makes of it
        ok = jnp.all(jnp.isfinite(reward))
        return {k: v if k == "reward" else jnp.where(ok, v, jnp.nan) for k, v in out.items()}

    from maxent_jax import _batched_fit
    from maxent_jax.likelihood import segment_length

    batched = (
        not many
        and mesh is None
        and horizon is not None
        and _batched_fit.covers(
            kind="demos", groups=None, horizon=horizon, gradient=gradient, optimizer=optimizer, ll_opts=()
        )
    )

    if batched:
        # One shared MDP: the grid's fits run on the explicit-batch kernels (maxent_jax.batched),
        # the same numbers as the vmapped fits (tests/test_sweep.py) without JAX's batch-first
        # gathers; the temperature scales the reward (1 / tau) per grid point.
        @jax.jit
        def batched_chunk(params, opt_state, lr, l2_, temp, i, env):
            del i
            m, d, _, _ = env
            m = checked_features(m)
            d = prepare(m, d, horizon)
            g = jnp.asarray(discount, lr.dtype)
            params, opt_state, hist = _batched_fit.run(
                params,
                opt_state,
                m,
                d,
                empirical_sa(m, d, horizon, g),
                lr,
                l2_,
                g,
                1.0 / temp,
                apply_fn=reward_model.apply,
                optimizer=opt_key,
                horizon=horizon,
                method=method,
                boundary=boundary,
                num_steps=chunk,
                max_iterations=10_000,
                every=segment_length(horizon, "auto", m),
            )
            return params, opt_state, mj.History(*hist)

    if mesh is None:

        def vm(fn, in_axes):
            return jax.jit(jax.vmap(fn, in_axes=in_axes))
    else:
        from maxent_jax.sharding import sharded_vmap

        def vm(fn, in_axes):
            return sharded_vmap(fn, in_axes=in_axes, mesh=mesh)

    return (
        vm(init_point, (0, 0, 0, None, None)),
        batched_chunk if batched else vm(chunk_point, (0, 0, 0, 0, 0, 0, None)),
        vm(eval_point, (0, 0, 0, None)),
    )
