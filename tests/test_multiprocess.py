"""Two processes on 127.0.0.1 against one process (``jax.distributed``, gloo CPU collectives).

Each of the two processes sees 2 simulated CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``), so ``batch_mesh()`` spans 4 devices over
2 processes; a third, plain process with one device computes the reference. All three run the same
script (``WORKER``) on the same full inputs, in float64, and write their results to an ``.npz``;
the test compares them at 1e-12. Bounded: a free port chosen by binding port 0, a timeout, and
every process killed if anything fails.
"""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT_S = 300

WORKER = textwrap.dedent(
    r"""
    import sys
    role, out = sys.argv[1], sys.argv[2]
    import jax
    jax.config.update("jax_enable_x64", True)
    if role != "one":
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=sys.argv[3], num_processes=2,
                                   process_id=int(role), initialization_timeout=120)
        assert (jax.process_count(), jax.device_count(), jax.local_device_count()) == (2, 4, 2)
    else:
        assert (jax.process_count(), jax.device_count()) == (1, 1)
    import jax.numpy as jnp, numpy as np
    import maxent_jax as mj
    from maxent_jax import sharding
    from maxent_jax.sweep import sweep

    mesh = sharding.batch_mesh() if role != "one" else None
    res = {}
    rng = np.random.default_rng(0)

    # 1. a sweep: 4 x 2 = 8 grid points, 2 per device, 4 per process
    S, A, T = 6, 3, 4
    P = rng.dirichlet(np.ones(S), size=(S, A))
    mdp = mj.TabularMDP(P, np.full(S, 1 / S), features=rng.normal(size=(S, 3)))
    expert = mj.soft_value_iteration(mdp, mdp.features @ np.array([1.0, -0.5, 0.2]), horizon=T)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, expert.policy,
                                     num_trajectories=20)
    sw = sweep(mdp, demos, horizon=T, learning_rate=[0.05, 0.1, 0.2, 0.4], l2=[0.0, 0.1],
               steps=5, mesh=mesh)
    if mesh is not None:  # the grid really was split, and every process holds all of it
        assert len(sw.params.sharding.device_set) == 4 and not sw.params.is_fully_addressable
    res["sweep_params"], res["sweep_reward"] = np.asarray(sw.params), np.asarray(sw.reward)
    res["sweep_loss"] = np.asarray(sw.history.loss)
    res["sweep_rows"] = np.array([[r["final_loss"], r["train_log_likelihood"]] for r in sw.rows])

    # 2. goal-conditioned: 5 destinations over 4 devices (padded), 2 trajectories per goal
    S, A, H = 12, 3, 8
    succ = rng.integers(S, size=(S, A, 2))
    sp = mj.SparseMDP(succ, rng.dirichlet(np.ones(2), size=(S, A)), np.full(S, 1 / S),
                      features=rng.normal(size=(S, 2)))
    goals = np.array([0, 3, 5, 7, 11])
    theta = np.array([0.4, -0.3])
    vals = mj.soft_value_iteration(sp, sp.features @ theta - 1.0, horizon=H, boundary="goal",
                                   goal=goals)
    origins = np.repeat(np.array([1, 2, 4, 6, 9]), 2)
    goal_of = np.repeat(goals, 2)
    states = np.repeat(origins[:, None], 4, axis=1)
    actions = np.zeros((10, 3), int)
    lengths = np.zeros(10, int)
    sim = np.random.default_rng(1)  # sample moves of each goal's policy, stopping at the goal
    for i in range(10):
        s = int(origins[i])
        for t in range(3):
            if s == goal_of[i]:
                break
            pi = np.asarray(vals.policy[i // 2, t, s])
            a = int(sim.choice(A, p=pi / pi.sum()))
            k = int(sim.choice(2, p=np.asarray(sp.probabilities[s, a])))
            actions[i, t], s = a, int(succ[s, a, k])
            states[i, t + 1:], lengths[i] = s, t + 1
    gd = mj.Demonstrations(states, actions, lengths=lengths, goals=goal_of)

    def ll(th):
        return mj.log_likelihood(sp, sp.features @ th - 1.0, gd, horizon=H, boundary="goal",
                                 mesh=mesh)

    value, grad = jax.value_and_grad(ll)(jnp.asarray(theta))
    res["ll"], res["ll_grad"] = np.asarray(value), np.asarray(grad)
    v = mj.soft_value_iteration(sp, sp.features @ theta - 1.0, horizon=H, boundary="goal",
                                goal=goals, mesh=mesh)
    res["goal_v"] = np.asarray(v.v)

    # 3. a fit with mesh=
    fit = mj.fit(sp, gd, horizon=H, boundary="goal", steps=5, learning_rate=0.1, mesh=mesh)
    res["fit_params"], res["fit_loss"] = np.asarray(fit.params), np.asarray(fit.history.loss)

    # 4. one graph's states split over the 4 devices of both processes, kernels on: in each
    # process's compiled program the kernels take S / 4 rows and only the value vector is
    # gathered (tests/test_sharding_placement.py's check_placement); the likelihood's per-action kernels
    # run at this S with the per-action threshold lowered
    import maxent_jax.mdp
    from jax.experimental import multihost_utils
    sys.path.insert(0, "tests")
    from test_sharding_placement import check_placement
    from jax.sharding import NamedSharding, PartitionSpec as P
    maxent_jax.mdp.PER_ACTION_MIN_ELEMENTS = 1
    S, A, B, T, N = 256, 4, 4, 5, 8
    big = mj.SparseMDP(rng.integers(S, size=(S, A, B)), rng.dirichlet(np.ones(B), size=(S, A)),
                       np.full(S, 1 / S), features=rng.normal(size=(S, 2)))
    sd = mj.Demonstrations(rng.integers(S, size=(N, T + 1)), rng.integers(A, size=(N, T)))
    r = jnp.asarray(rng.normal(size=S))

    def state_grad(m, r):
        return jax.value_and_grad(lambda r: mj.log_likelihood(m, r, sd, horizon=T))(r)

    def state_forward(m, r):
        res = mj.soft_value_iteration(m, r, horizon=T)
        return res.v, mj.state_visitation(m, res.policy)

    if mesh is not None:
        big, r = sharding.shard_states(big, mesh), jax.device_put(r, NamedSharding(mesh, P("batch")))
    f = jax.jit(lambda m, r: (state_grad(m, r), state_forward(m, r)))  # one program, all four kernels
    if mesh is not None:
        check_placement(f.lower(big, r).compile().as_text(), S, 4,
                        ("SoftBackupValue", "SoftBackupVjp", "SoftBackupPolicy", "Push"), "f64")
    outs = f(big, r)
    if mesh is not None:
        outs = multihost_utils.process_allgather(outs, tiled=True)
    for i, x in enumerate(jax.tree_util.tree_leaves(outs)):
        res[f"state_{i}"] = np.asarray(x)

    np.savez(out, **res)
    print("DONE", role, flush=True)
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(role, out, args, devices):
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    log = open(out + ".log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, role, out, *args],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        cwd=REPO,
        start_new_session=True,
    )
    return proc, log


def test_two_processes_equal_one_process(tmp_path):
    coordinator = f"127.0.0.1:{_free_port()}"
    runs = {}
    try:
        for role, devices in (("0", 2), ("1", 2), ("one", 1)):
            out = str(tmp_path / f"{role}.npz")
            runs[role] = (*_start(role, out, [coordinator], devices), out)
        # wait for all three, but stop at the first failure (its peer would wait on it)
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            codes = [proc.poll() for proc, _, _ in runs.values()]
            if all(c is not None for c in codes) or any(c not in (None, 0) for c in codes):
                break
            time.sleep(0.2)
    finally:
        for proc, log, _ in runs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            log.close()
    logs = {role: open(out + ".log").read() for role, (_, _, out) in runs.items()}
    for role, (proc, _, _) in runs.items():
        assert proc.returncode == 0, (
            f"process {role} exited {proc.returncode} (-9: killed, "
            f"after a peer failed or {TIMEOUT_S} s)\n" + "\n".join(f"--- {r}:\n{t[-4000:]}" for r, t in logs.items())
        )
    one = np.load(runs["one"][2])
    for role in ("0", "1"):
        got = np.load(runs[role][2])
        assert sorted(got.files) == sorted(one.files)
        for k in one.files:
            # float64 on both sides, the same arithmetic per element: only reduction order may
            # differ (sums of <= 20 terms of size ~10), hence 1e-12.
            np.testing.assert_allclose(got[k], one[k], rtol=1e-12, atol=1e-12, err_msg=f"process {role} of 2, {k}")
