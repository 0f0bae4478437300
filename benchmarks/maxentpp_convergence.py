"""How many backward steps MaxEnt (``boundary="goal"``) and MaxEnt++ (``boundary="shortest_path"``)
need before the route log-likelihood and its gradient stop moving.

    python3 benchmarks/maxentpp_convergence.py                 # DRT and Helsinki maps
    python3 benchmarks/maxentpp_convergence.py --maps drt --trips 100

For each map: simulated drivers and trips as in ``maxent-jax routes`` (Boltzmann drivers, popular
destinations) and the core
route model (``route_mdp``, ``Demonstrations(goals=)``, ``method="ziebart2008"``). For horizons T
from the longest trip L upwards, the mean log-likelihood and its gradient wrt theta
(``jax.grad``) are compared with their converged values (``boundary="goal"`` at T = ``--ref-factor``
x L; both boundaries agree there, the script prints by how much). A boundary "needs" the smallest
T of the grid at which |LL - LL*| <= tol and max |grad - grad*| <= tol. MaxEnt++ also runs
Bellman-Ford sweeps to build its boundary (counted: the most sweeps any destination needs).

Costs: the population's mean costs in nats (``weights / temperature``) times a scale c. A fixed
point exists only when the number of paths grows more slowly than their weight shrinks: the
spectral radius rho of M = Σ_a e^{r(s,a)} [s -> succ(s, a)] must be < 1. With c = 1 it is > 1 on
both maps (cheap U-turn loops on short segments), so LL(T) keeps falling as T grows for either
boundary; the script prints rho at c = 1 and picks c so that rho = ``--rho`` (default 0.9).
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import maxent_jax as mj
from maxent_jax.routing import drivers as DR
from maxent_jax.routing import maxent as M
from maxent_jax.routing import network
from maxent_jax.routing.features import route_features


def bellman_ford_sweeps(succ, mask, reward, goal):
    """Sweeps until the hard values to ``goal`` stop changing (NumPy, for the report)."""
    v = np.full(succ.shape[0], -np.inf)
    v[goal] = 0.0
    for k in range(1, 100_000):
        q = np.where(mask, reward + v[succ], -np.inf)
        new = q.max(1)
        new[goal] = 0.0
        if np.array_equal(new, v):
            return k
        v = new
    raise RuntimeError("no convergence")


def spectral_radius(succ, mask, reward, iterations=3000):
    """rho(M), M[s, s'] = Σ_a e^{r(s,a)} [succ(s, a) = s'], by power iteration on (M + I) / 2
    (the shift makes it aperiodic; M >= 0)."""
    w = np.where(mask, np.exp(reward), 0.0)
    x = np.ones(succ.shape[0])
    lam = 0.0
    for _ in range(iterations):
        y = np.zeros_like(x)
        np.add.at(y, succ.reshape(-1), (w * x[:, None]).reshape(-1))  # (M^T x)
        y = 0.5 * (y + x)
        lam, x = np.linalg.norm(y) / np.linalg.norm(x), y / np.linalg.norm(y)
    return 2 * lam - 1


def run_map(name, args):
    net = network.load_sumo() if name == "drt" else network.load_helsinki()
    f = route_features(net)
    drivers = DR.simulate_drivers(f, num_drivers=args.drivers, seed=args.seed)
    cands, prior = DR.popular_destinations(net, args.destinations, seed=args.seed + 1)
    trips = DR.simulate_trips(
        net,
        f,
        drivers,
        num_trips=args.trips,
        min_steps=4,
        destinations=cands,
        destination_prior=prior,
        model="boltzmann",
        seed=args.seed + 2,
    )
    batch, L = M.make_batch(trips, net, f, slack=0.0)
    demos = mj.Demonstrations(batch.states, batch.actions, batch.lengths, goals=batch.goals)
    mdp = M.route_mdp(f)
    base = (drivers.weights / drivers.temperature[:, None]).mean(0)
    r1 = -np.einsum("sak,k->sa", f.features, base)
    rho1 = spectral_radius(f.successors, f.mask, r1)
    lo, hi = 1.0, 1.0
    while spectral_radius(f.successors, f.mask, hi * r1) > args.rho:
        lo, hi = hi, 2 * hi
    for _ in range(30):  # bisection on the scale (rho falls as the costs grow)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_radius(f.successors, f.mask, mid * r1, 600) > args.rho else (lo, mid)
    scale = hi
    theta = jnp.asarray(scale * base, jnp.float32)
    goals = np.unique(np.asarray(batch.goals))
    reward = scale * r1
    sweeps = max(bellman_ford_sweeps(f.successors, f.mask, reward, int(g)) for g in goals)

    def value_and_grad(T, boundary):
        fn = jax.jit(
            jax.value_and_grad(
                lambda th, m: mj.log_likelihood(
                    m,
                    -jnp.einsum("sak,k->sa", m.features, th),
                    demos,
                    horizon=T,
                    method="ziebart2008",
                    boundary=boundary,
                )
            )
        )
        out = jax.block_until_ready(fn(theta, mdp))
        t = time.perf_counter()
        out = jax.block_until_ready(fn(theta, mdp))
        return float(out[0]), np.asarray(out[1], np.float64), time.perf_counter() - t

    T_ref = args.ref_factor * L
    ll_ref, g_ref, _ = value_and_grad(T_ref, "goal")
    ll_pp, g_pp, _ = value_and_grad(T_ref, "shortest_path")
    grid = sorted({L + int(round(L * x)) for x in args.grid} | {L})
    rows = []
    for boundary in ("goal", "shortest_path"):
        need = None
        for T in grid:
            ll, g, sec = value_and_grad(T, boundary)
            e_ll, e_g = abs(ll - ll_ref), float(np.abs(g - g_ref).max())
            if not args.quiet:
                print(
                    f"  {name} {boundary:13s} T = {T:4d}: |dLL| {e_ll:.2e}, max|dgrad| {e_g:.2e}, {sec * 1e3:.0f} ms",
                    flush=True,
                )
            if e_ll <= args.tol and e_g <= args.tol:
                need = (T, sec)
                break
        rows.append((boundary, need))
    return dict(
        rho1=rho1,
        scale=scale,
        name=net.name,
        S=net.num_segments,
        trips=len(trips),
        G=goals.size,
        L=L,
        T_ref=T_ref,
        agree=(abs(ll_pp - ll_ref), float(np.abs(g_pp - g_ref).max())),
        sweeps=sweeps,
        rows=rows,
        grid_max=grid[-1],
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", nargs="+", choices=("drt", "helsinki"), default=("drt", "helsinki"))
    p.add_argument("--trips", type=int, default=200)
    p.add_argument("--destinations", type=int, default=40)
    p.add_argument("--drivers", type=int, default=20)
    p.add_argument("--rho", type=float, default=0.9, help="spectral radius to scale the costs to")
    p.add_argument("--tol", type=float, default=1e-4)
    p.add_argument("--ref-factor", type=int, default=8, help="reference horizon = this x L")
    p.add_argument(
        "--grid",
        type=float,
        nargs="+",
        default=(
            0.0,
            0.02,
            0.04,
            0.06,
            0.08,
            0.1,
            0.125,
            0.15,
            0.2,
            0.25,
            0.3,
            0.4,
            0.5,
            0.75,
            1.0,
            1.5,
            2.0,
            3.0,
            4.0,
            6.0,
        ),
        help="horizons tried: L x (1 + x)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    results = [run_map(m, args) for m in args.maps]
    print(
        "\n| map | segments | trips / destinations | rho at c = 1 | cost scale c | "
        "longest trip L | MaxEnt: steps T | "
        "MaxEnt++: steps T (+ Bellman-Ford sweeps) | speed-up in backward steps | "
        "grad step at that T: MaxEnt / MaxEnt++ |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in results:
        (_, n_goal), (_, n_pp) = r["rows"]
        fmt = lambda n: f"{n[0]}" if n else f"> {r['grid_max']}"  # noqa: E731
        speed = f"{n_goal[0] / n_pp[0]:.1f}x" if n_goal and n_pp else "n/a"
        secs = f"{n_goal[1] * 1e3:.0f} ms / {n_pp[1] * 1e3:.0f} ms" if n_goal and n_pp else "n/a"
        print(
            f"| {r['name']} | {r['S']} | {r['trips']} / {r['G']} | {r['rho1']:.2f} | "
            f"{r['scale']:.2f} | {r['L']} | {fmt(n_goal)} | "
            f"{fmt(n_pp)} (+ {r['sweeps']}) | {speed} | {secs} |"
        )
    for r in results:
        print(
            f"{r['name']}: at T = {r['T_ref']} the boundaries differ by {r['agree'][0]:.1e} in "
            f"LL and {r['agree'][1]:.1e} in the gradient (tolerance {args.tol:g})"
        )
    print(f"jax {jax.__version__}, backend {jax.default_backend()}")


if __name__ == "__main__":
    main()
