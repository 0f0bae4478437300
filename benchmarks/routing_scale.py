"""One MaxEnt gradient step over a batch of destinations on the 300,000-segment synthetic city,
with the core engine: ``SparseMDP`` + ``log_likelihood`` with per-trajectory goals + ``jax.grad``.

    python3 benchmarks/routing_scale.py                      # 300k segments, 8 destinations
    python3 benchmarks/routing_scale.py --segments 20000 --checkpoint-every none
    python3 benchmarks/routing_scale.py --closed              # the MDP closed over by the jit
    python3 benchmarks/routing_scale.py --segments 20000 --goal-batch-size 8
    python3 benchmarks/routing_scale.py --destinations 1 --profile 25   # XLA fusions of one step

The route model is the one of ``maxent_jax.routing`` (``route_mdp``, ``make_batch``:
``method="ziebart2008"``, ``boundary="goal"``, B = 1, one trip per destination). Reports network
build, features, trip simulation, the first gradient step (compile + run) and the steady-state
step, then the same for the forward pass alone (the log-likelihood without its gradient): wall
time and process CPU time (all threads; wall time depends on how many cores are free), and the
process's peak resident memory (``ru_maxrss``) after the gradient steps. Last, the issue's "exp
bound" (destinations x T x transitions x 4 passes x 3 transcendental ops, at the cost of one
``jnp.exp`` per element measured in the same process) and its fraction of the gradient step, and
the step's primitive floor (``primitive_floor``: the gathers, log-sum-exp, exps and scatter-adds
a step is made of, each timed alone on this MDP in the same process).
Then the gradient step with the native CPU kernels off (``MAXENT_JAX_NATIVE=0``: XLA runs the
jnp backup; ``maxent_jax/_backup.py``), compiled in the same process and called alternately with
the default step, and the ratio (``--no-baseline`` skips it).
``--profile N``: then one more gradient step under ``jax.profiler``, and its N costliest events
(XLA fusions, per step and per call; benchmarks/hotspots.py's trace summary).
"""

import argparse
import os
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

# benchmarks/_peer_common.py's exp timer, batched.py's timer and hotspots.py's trace summary (a
# script's own folder is on sys.path)
import _peer_common as pc
from batched import median_times
from hotspots import trace_summary

import maxent_jax as mj
from maxent_jax.routing import city, drivers, features, maxent


def peak_gib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def primitive_floor(mdp, horizon: int, reps: int = 3):
    """Per destination and step (ms of process CPU time, median of ``reps``), the costs of the
    primitives one backup step is made of, each as a jitted ``lax.scan`` of ``horizon`` steps on
    this MDP's own successor arrays: the A successor gathers V[succ_a], the log-sum-exp over the
    A actions (A exps, a log, the max), A exps alone, and the A scatter-adds of reverse mode.

    The gradient with each step checkpointed (the default at this scale) runs per destination
    and step a forward backup (gathers + log-sum-exp), its recomputation in reverse mode (gathers
    + exps) and the transpose (scatter-adds); ``floor`` is their sum: what the step costs if
    nothing else ran (no masks, selects, products or accumulations)."""
    succ = jnp.asarray(mdp.successors[..., 0].T)  # [A, S]
    A, S = succ.shape
    rng = np.random.default_rng(0)
    r = jnp.asarray(-rng.uniform(0.5, 1.5, size=(A, S)), jnp.float32)
    v0 = jnp.asarray(-rng.uniform(0.0, 50.0, size=S), jnp.float32)

    def gathers(v):
        return sum(v[succ[a]] for a in range(A)) * 0.25 - 0.1

    def log_sum_exp(v):
        xs = [r[a] + v for a in range(A)]
        m = xs[0]
        for x in xs[1:]:
            m = jnp.maximum(m, x)
        return m + jnp.log(sum(jnp.exp(x - m) for x in xs)) - 1.0

    def exps(v):
        return sum(jnp.exp(r[a] + 0.01 * v) for a in range(A)) - 3.0

    def scatters(v):
        out = jnp.zeros(S, v.dtype)
        for a in range(A):
            out = out.at[succ[a]].add(r[a] * v)
        return 0.3 * out

    ms = {}
    for name, body in (("gathers", gathers), ("log-sum-exp", log_sum_exp), ("exps", exps), ("scatter-adds", scatters)):
        fn = jax.jit(lambda v, body=body: jax.lax.scan(lambda c, _: (body(c), None), v, None, length=horizon)[0])
        ms[name] = median_times(fn, (v0,), reps)[1] / horizon * 1e3
    ms["floor"] = 2 * ms["gathers"] + ms["log-sum-exp"] + ms["exps"] + ms["scatter-adds"]
    return ms


def _every(text):
    if text == "auto":
        return "auto"
    if text.lower() == "none":
        return None
    return int(text)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--segments", type=int, default=300_000, help="target number of segments")
    p.add_argument("--destinations", type=int, default=8, help="trips (one per destination)")
    p.add_argument("--min-steps", type=int, default=60, help="shortest trip, moves")
    p.add_argument("--max-steps", type=int, default=120, help="longest trip, moves")
    p.add_argument(
        "--goal-batch-size",
        type=lambda x: x if x == "auto" else int(x),
        default="auto",
        help='log_likelihood(goal_batch_size=): destinations per vmapped chunk, or "auto"',
    )
    p.add_argument(
        "--checkpoint-every",
        type=_every,
        default="auto",
        help='log_likelihood(checkpoint_every=): "auto" (sqrt T), an int, or none',
    )
    p.add_argument("--repeats", type=int, default=2, help="timed calls after the first")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--closed", action="store_true", help="close the jitted step over the MDP (its arrays become XLA constants)"
    )
    p.add_argument(
        "--no-baseline", action="store_true", help="skip the step with the native kernels off (MAXENT_JAX_NATIVE=0)"
    )
    p.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="N",
        help="trace one more gradient step and list its N costliest XLA fusions",
    )
    args = p.parse_args(argv)
    rows = []
    t = time.perf_counter()
    net = city.city_for_size(args.segments, seed=args.seed)
    rows.append(("build city [s]", time.perf_counter() - t))
    t = time.perf_counter()
    f = features.route_features(net)
    rows.append(("features [S, A, K] [s]", time.perf_counter() - t))
    print(
        f"{net.name}: {net.num_segments} segments, {net.num_transitions} transitions, "
        f"A = {f.successors.shape[1]}, K = {f.num_features}",
        flush=True,
    )
    t = time.perf_counter()
    dr = drivers.simulate_drivers(f, num_drivers=4, seed=args.seed)
    trips = drivers.simulate_trips(
        net,
        f,
        dr,
        num_trips=args.destinations,
        min_steps=args.min_steps,
        max_steps=args.max_steps,
        model="perturbed",
        seed=args.seed,
        max_tries=200,
    )
    rows.append((f"simulate {args.destinations} trips (Dijkstra) [s]", time.perf_counter() - t))
    batch, T = maxent.make_batch(trips, net, f)
    demos = mj.Demonstrations(batch.states, batch.actions, batch.lengths, goals=batch.goals)
    G = int(np.unique(np.asarray(batch.goals)).size)
    print(
        f"trips: {len(trips)}, distinct destinations {G}, moves "
        f"{int(trips.num_steps.min())}..{int(trips.num_steps.max())}, horizon T = {T}, "
        f"goal_batch_size {args.goal_batch_size}, checkpoint_every {args.checkpoint_every}",
        flush=True,
    )
    mdp = maxent.route_mdp(f)
    theta = jnp.asarray(maxent.initial_costs(f))
    rows.append(("peak RSS before the first step [GiB]", peak_gib()))

    def objective(th, mdp):
        reward = -jnp.einsum("sak,k->sa", mdp.features, th)
        return mj.log_likelihood(
            mdp,
            reward,
            demos,
            horizon=T,
            method="ziebart2008",
            boundary="goal",
            goal_batch_size=args.goal_batch_size,
            checkpoint_every=args.checkpoint_every,
        )

    # The MDP as an argument (what fit and routing.objective_fn do), or closed over (--closed:
    # its arrays are then XLA constants, which the engine keeps out of constant folding).
    if args.closed:
        step = jax.jit(lambda th: jax.value_and_grad(objective)(th, mdp))
        forward = jax.jit(lambda th: objective(th, mdp))
        call_args = (theta,)
    else:
        step = jax.jit(jax.value_and_grad(objective))
        forward = jax.jit(objective)
        call_args = (theta, mdp)

    def timed(fn, label):
        t, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(*call_args))
        rows.append((f"first {label} (compile + run), wall [s]", time.perf_counter() - t))
        rows.append((f"first {label} (compile + run), process CPU [s]", time.process_time() - c))
        times, cpu = [], []
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            out = jax.block_until_ready(fn(*call_args))
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        rows.append((f"{label}, wall (median of {args.repeats}) [s]", float(np.median(times))))
        rows.append((f"{label}, process CPU time (median of {args.repeats}) [s]", float(np.median(cpu))))
        return out, float(np.median(cpu))

    out, grad_cpu = timed(step, "gradient step")
    rows.append(("peak RSS of the process [GiB]", peak_gib()))
    _, fwd_cpu = timed(forward, "forward pass (log-likelihood only)")
    # The exp bound of the issue: per destination and step, one exp per (state, action) entry
    # in each of ~4 passes (backward, its rematerialisation, reverse mode, the forward flow of
    # reverse mode), ~3 transcendental ops each; the exp's cost is measured here, in process.
    # Eight exps fused per element loaded (2^22 elements), so that memory traffic and the call's
    # fixed overhead do not count: the exp's own cost.
    ns_per_exp = pc.ns_per_exp(jnp.float32)
    bound = G * T * net.num_transitions * 4 * 3 * ns_per_exp * 1e-9
    rows.append(("one exp (8 fused per element) [ns]", ns_per_exp))
    rows.append(("exp bound: G x T x transitions x 4 passes x 3 ops [s]", bound))
    rows.append(("exp bound / gradient step CPU time", bound / grad_cpu))
    rows.append(("forward pass / gradient step (CPU)", fwd_cpu / grad_cpu))
    # The floor of this formulation: per destination and step, the primitives the gradient
    # cannot do without (primitive_floor), timed in this process on this MDP.
    floor = primitive_floor(mdp, T)
    for name in ("gathers", "log-sum-exp", "exps", "scatter-adds"):
        rows.append((f"per destination and step: {name}, CPU [ms]", floor[name]))
    floor_s = G * T * floor["floor"] * 1e-3
    rows.append(("primitive floor: G x T x (2 gathers + log-sum-exp + exps + scatter-adds), CPU [s]", floor_s))
    rows.append(("gradient step CPU time / primitive floor", grad_cpu / floor_s))
    native = "custom_call" in step.lower(*call_args).as_text()
    rows.append(("native CPU kernels in the step (1 yes, 0 no)", float(native)))
    if not args.no_baseline:
        # The same step with the kernels off, compiled now (the switch acts when a program is
        # lowered), and both called alternately: the machine's load changes within minutes.
        saved = os.environ.get("MAXENT_JAX_NATIVE")
        os.environ["MAXENT_JAX_NATIVE"] = "0"
        try:
            fn = (
                (lambda th: jax.value_and_grad(objective)(th, mdp))
                if args.closed
                else (lambda th, m: jax.value_and_grad(objective)(th, m))
            )
            t = time.perf_counter()
            xla_step = jax.jit(fn).lower(*call_args).compile()
            rows.append(("kernels off: compile, wall [s]", time.perf_counter() - t))
        finally:
            if saved is None:
                del os.environ["MAXENT_JAX_NATIVE"]
            else:
                os.environ["MAXENT_JAX_NATIVE"] = saved
        assert "custom_call" not in xla_step.as_text()
        xla_out = jax.block_until_ready(xla_step(*call_args))
        cpu = {"on": [], "off": []}
        for i in range(max(args.repeats, 2)):
            for name, f in (("on", step), ("off", xla_step)) if i % 2 == 0 else (("off", xla_step), ("on", step)):
                c = time.process_time()
                jax.block_until_ready(f(*call_args))
                cpu[name].append(time.process_time() - c)
        on, off = float(np.median(cpu["on"])), float(np.median(cpu["off"]))
        rows.append(
            (f"kernels off (XLA): gradient step, process CPU (median of {len(cpu['off'])}, alternating) [s]", off)
        )
        rows.append(("kernels on: the same alternation, process CPU [s]", on))
        rows.append(("kernels on / off, CPU", on / off))
        rows.append(
            (
                "kernels on - off: largest |difference| in the gradient",
                float(np.max(np.abs(np.asarray(out[1]) - np.asarray(xla_out[1])))),
            )
        )
    print(f"mean log-prob {float(out[0]):.6f}, |grad| {np.linalg.norm(out[1]):.6f}", flush=True)
    print(
        f"\n| stage ({net.num_segments} segments, {net.num_transitions} transitions, "
        f"{G} destinations, T = {T}) | value |"
    )
    print("| --- | ---: |")
    for name, v in rows:
        print(f"| {name} | {v:.2f} |" if v == 0 or abs(v) >= 0.01 else f"| {name} | {v:.2e} |")
    print(f"\njax {jax.__version__}, backend {jax.default_backend()}, devices {jax.device_count()}")
    if args.profile:
        print(
            f"\none gradient step under jax.profiler, its {args.profile} costliest events "
            "(profiling slows the step down: compare them with each other)"
        )
        print("| event | ms per step | calls per step | ms per call |")
        print("| --- | ---: | ---: | ---: |")
        events = trace_summary(step, call_args, calls=1, top=args.profile + 20)
        # the executor's own spans enclose the fusions: leave them out
        events = [e for e in events if not e[0].startswith(("ThunkExecutor", "end:"))]
        for name, us, n in events[: args.profile]:
            print(f"| {name[:60]} | {us / 1e3:.1f} | {n} | {us / 1e3 / max(n, 1):.3f} |")


if __name__ == "__main__":
    main()
