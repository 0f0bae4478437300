"""maxent_jax against `imitation` (mce_irl) and `irl-maxent` on the same MDPs, same run.

    bash benchmarks/setup_peers.sh          # once: the peers' own venv in .venv-peers/
    python3 benchmarks/peers.py             # default suite (~10 min on the 2-core dev machine)
    python3 benchmarks/peers.py --quick     # smaller suite (~3 min)
    python3 benchmarks/peers.py --full      # peers at T = 200 on S = 4096 too, more repetitions

Work timed (median of several runs after a warm-up, maxent_jax's as many as fill a second;
compile time apart):
  pass = one backward (soft value iteration, causal, boundary "fixed") + forward (state
         visitation) pass; grad = one gradient of the demonstrations' log-likelihood w.r.t. the
         state reward (imitation: the work of one MCEIRL training step with a tabular reward).
"pass CPU": the process's CPU time per pass, all threads (maxent_jax: XLA's and the kernels'
threads; the peers: NumPy's and torch's). "exp bound / pass CPU": the exps and logs the pass
cannot do without (per step, one exp per (state, action) and one log per state), at the cost of
one exp measured in the same process, over the pass's CPU time: the share of the pass an ideal
kernel would still spend.
Peers run in a subprocess of .venv-peers (benchmarks/_peer_worker.py), one per case, so their
peak RSS is their own; each maxent_jax case also runs in its own subprocess for the same reason.
Before a maxent_jax case is timed, its state visitation must agree with imitation's
`mce_occupancy_measures` (1e-6 in float64, 1e-3 in float32; where the dense array is too large for
the peers, with the NumPy reference in _peer_common.numpy_mce_sparse) or it is not timed.

Writes benchmarks/out/peers.json and benchmarks/plots/peers_time_vs_S.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import _peer_common as pc

PEERS = ("imitation", "irl-maxent")
PEER_DENSE_LIMIT = 600 * 2**20  # largest dense float64 [S, A, S] array handed to the peers


# --------------------------------------------------------------------------------------------
# one maxent_jax case (runs in a fresh subprocess: `peers.py --_case JSON`)
# --------------------------------------------------------------------------------------------


def run_jax_case(spec) -> dict:
    import jax

    if spec["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    dtype = jnp.float64 if spec["dtype"] == "float64" else jnp.float32
    horizon = spec["horizon"]
    batched = bool(spec.get("batch"))
    t0 = time.perf_counter()
    case = pc.jax_case(
        spec["kind"],
        spec["size"],
        horizon=horizon,
        dtype=dtype,
        batch=spec.get("batch", 0),
        seed=spec.get("seed", 0),
        num_actions=spec.get("num_actions", 4),
    )
    ms, pass_fn, grad_fn = case.mdps_np, case.pass_fn, case.grad_fn
    mdp, reward, demo = case.mdp, case.reward, case.demos
    del case
    build_s = time.perf_counter() - t0

    res = {"spec": spec, "build_s": build_s, "device": str(jax.devices()[0])}

    # compile (timed apart), then correctness: a fast wrong answer does not count
    pass_c, res["pass_compile_s"] = pc.compile_fn(pass_fn, (mdp, reward))
    visitation = np.asarray(pass_c(mdp, reward))
    res["out_dtype"] = str(visitation.dtype)
    if visitation.dtype != np.dtype(spec["dtype"]):
        res["error"] = f"output dtype {visitation.dtype} != {spec['dtype']}"
        return res
    vis = visitation if batched else visitation[None]
    tol = 1e-6 if spec["dtype"] == "float64" else 1e-3
    if spec.get("ref"):
        ref = np.load(spec["ref"])["visitation"]
        res["ref"] = "imitation"
    else:
        ref = np.stack([pc.numpy_mce(m, horizon)[1] for m in ms])
        res["ref"] = "numpy"
    err = float(np.max(np.abs(vis.astype(np.float64) - ref)))
    res["max_abs_err"] = err
    res["agree"] = bool(err <= tol)
    if not res["agree"]:
        res["error"] = f"visitation differs from {res['ref']} by {err:.3g} > {tol:g}"
        return res
    del visitation, vis, ref

    reps, warmup = spec["reps"], spec.get("warmup", 1)
    # calls of milliseconds: as many as fill a second (the peers' calls take seconds each)
    res["pass_s"], res["pass_min_s"], _ = pc.time_calls(
        pass_c, (mdp, reward), reps=reps, warmup=warmup, min_seconds=1.0
    )
    # The pass's exp bound, the exp's cost measured here, against the pass's CPU time
    res["ns_per_exp"] = pc.ns_per_exp(dtype)
    res["pass_cpu_s"] = pc.cpu_per_call(pass_c, (mdp, reward))
    res["exp_bound_s"] = pc.pass_transcendentals(ms, horizon) * res["ns_per_exp"] * 1e-9
    del pass_c
    if spec.get("grad", True):
        grad_c, res["grad_compile_s"] = pc.compile_fn(grad_fn, (mdp, reward, demo))
        res["grad_s"], res["grad_min_s"], g = pc.time_calls(
            grad_c, (mdp, reward, demo), reps=reps, warmup=warmup, min_seconds=1.0
        )
        res["grad_finite"] = bool(np.all(np.isfinite(np.asarray(g))))
    res["maxrss_bytes"] = pc.maxrss_bytes()
    return res


def spawn_jax_case(spec, timeout=1800) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--_case", json.dumps(spec)]
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    if p.returncode != 0:
        return {"spec": spec, "error": f"subprocess failed (rc={p.returncode}): {p.stderr.strip()[-800:]}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# peers (subprocess in .venv-peers)
# --------------------------------------------------------------------------------------------


def peers_python(venv) -> str | None:
    py = os.path.join(venv, "bin", "python")
    return py if os.path.exists(py) else None


def run_peer(py, peer, spec, workdir, *, grad=True) -> dict:
    ms = pc.make_batch(
        spec["kind"],
        spec["size"],
        batch=spec.get("batch", 0),
        seed=spec.get("seed", 0),
        num_actions=spec.get("num_actions", 4),
    )
    job = {
        "peer": peer,
        "horizon": spec["horizon"],
        "reps": spec["peer_reps"],
        "warmup": spec["peer_warmup"],
        "grad": int(grad and peer == "imitation"),
        "reward": np.stack([m.reward for m in ms]),
        "initial": np.stack([m.initial for m in ms]),
    }
    if ms[0].sparse:
        job["successors"] = np.stack([m.successors for m in ms])
        job["probabilities"] = np.stack([m.probabilities for m in ms])
    else:
        job["transitions"] = np.stack([m.transitions for m in ms])
    if job["grad"]:
        counts = []
        for i, m in enumerate(ms):
            states, _ = pc.sample_demos(m, spec["horizon"], 32, seed=100 + i)
            counts.append(np.bincount(states.ravel(), minlength=m.num_states) / states.shape[0])
        job["demo_counts"] = np.stack(counts)
    inp = os.path.join(workdir, f"{peer}_in.npz")
    outp = os.path.join(
        workdir, f"{peer}_out_{spec['kind']}_{spec['size']}_{spec['horizon']}_{spec.get('batch', 0)}.npz"
    )
    np.savez(inp, **job)
    del job, ms
    t0 = time.perf_counter()
    p = subprocess.run([py, os.path.join(HERE, "_peer_worker.py"), inp, outp], capture_output=True, text=True)
    os.remove(inp)
    if p.returncode != 0:
        return {"peer": peer, "error": p.stderr.strip()[-800:]}
    o = np.load(outp)
    res = {
        "peer": peer,
        "pass_s": pc.median(o["pass_times"]),
        "maxrss_bytes": int(o["maxrss_bytes"]),
        "version": str(o["version"]),
        "wall_s": time.perf_counter() - t0,
        "out": outp,
    }
    if "pass_cpu_times" in o:  # the process's CPU time, all threads (NumPy's BLAS included)
        res["pass_cpu_s"] = pc.median(o["pass_cpu_times"])
    if "grad_times" in o:
        res["grad_s"] = pc.median(o["grad_times"])
    return res


# --------------------------------------------------------------------------------------------
# suite
# --------------------------------------------------------------------------------------------


def suite(profile):
    quick, full = profile == "quick", profile == "full"
    sizes = {
        "sparse": [256, 1024, 4096] if quick else [256, 1024, 4096, 16384],
        "grid": [16, 32, 64] if quick else [16, 32, 64, 128],
        "dense": [256, 1024, 4096],
    }
    horizons = [50] if quick else [50, 200]
    # float64 (the peers' precision) at T = 50; float32 at every horizon
    dtypes_at = lambda h: ["float32"] if quick or h != 50 else ["float32", "float64"]  # noqa: E731
    cases = []
    for kind, ss in sizes.items():
        for size in ss:
            s = size * size if kind == "grid" else size
            for horizon in horizons:
                big = s * 4 * s * 8 > 128 * 2**20  # peers' dense array over 128 MiB
                peer_ok = s * 4 * s * 8 <= PEER_DENSE_LIMIT and (horizon == 50 or full or not big)
                cases.append(
                    dict(
                        kind=kind,
                        size=size,
                        num_states=s,
                        horizon=horizon,
                        dtypes=dtypes_at(horizon),
                        reps=3 if (kind == "dense" and s >= 4096) else 5,
                        peers=peer_ok,
                        peer_reps=2 if big and not full else 3,
                        peer_warmup=0 if big and not full else 1,
                    )
                )
    nb = 64 if quick else 256
    cases.append(
        dict(
            kind="sparse",
            size=256,
            num_states=256,
            horizon=50,
            dtypes=dtypes_at(50),
            reps=5,
            batch=nb,
            peers=True,
            peer_reps=2,
            peer_warmup=1,
            peer_grad=False,
        )
    )
    if not quick:
        # memory target: S = 300,000, 900,000 actions (A = 3), B = 4, T = 300, float32
        cases.append(
            dict(
                kind="sparse",
                size=300_000,
                num_states=300_000,
                num_actions=3,
                horizon=300,
                dtypes=["float32"],
                reps=1,
                warmup=1,
                peers=False,
                memory=True,
            )
        )
    return cases


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="smaller suite (T = 50, float32, S <= 4096, batch of 64)")
    g.add_argument("--full", action="store_true", help="peers on every case, more repetitions")
    ap.add_argument("--no-peers", action="store_true", help="maxent_jax only")
    ap.add_argument("--venv", default=os.path.join(ROOT, ".venv-peers"), help="peers' venv")
    ap.add_argument("--json", default=os.path.join(HERE, "out", "peers.json"))
    ap.add_argument(
        "--plot",
        default=None,
        help="PNG to draw (default: benchmarks/plots/peers_time_vs_S.png, and only for a run "
        "without --only, so that a partial run does not replace README.md's plot)",
    )
    ap.add_argument("--only", default=None, help="comma-separated kinds to run (sparse,grid,dense,batch,memory)")
    ap.add_argument("--replot", default=None, metavar="JSON", help="only redraw --plot from a saved --json")
    ap.add_argument("--_case", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._case is not None:
        pc.dump_json(run_jax_case(json.loads(args._case)))
        return 0

    if args.only:
        unknown = set(args.only.split(",")) - {"sparse", "grid", "dense", "batch", "memory"}
        if unknown:
            raise ValueError(
                f"--only: unknown case kinds {sorted(unknown)} "
                "(expected a comma-separated subset of sparse,grid,dense,batch,memory)"
            )
    if args.plot is None and (args.replot or not args.only):
        args.plot = os.path.join(HERE, "plots", "peers_time_vs_S.png")
    if args.replot:
        with open(args.replot) as f:
            plot(json.load(f)["records"], args.plot)
        return 0
    profile = "quick" if args.quick else "full" if args.full else "default"
    py = None if args.no_peers else peers_python(args.venv)
    if not args.no_peers and py is None:
        print(
            f"peers venv not found at {args.venv}: run `bash benchmarks/setup_peers.sh` (or pass --no-peers)",
            file=sys.stderr,
        )
        return 2
    bw = bw_start = pc.memcpy_bandwidth()
    print(
        f"# maxent_jax vs peers, profile={profile}, {pc.load_note()}, "
        f"memcpy bandwidth {bw / 1e9:.1f} GB/s (read+write)",
        flush=True,
    )
    cases = suite(profile)
    if args.only:
        keep = set(args.only.split(","))
        cases = [
            c for c in cases if (("batch" if c.get("batch") else "memory" if c.get("memory") else c["kind"]) in keep)
        ]
    rows, records = [], []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="maxent_peers_") as work:
        for c in cases:
            label = "batch" if c.get("batch") else "memory" if c.get("memory") else c["kind"]
            m0 = pc.make_mdp(c["kind"], c["size"], num_actions=c.get("num_actions", 4))
            peer_res = {}
            if py and c["peers"]:
                for peer in PEERS:
                    peer_res[peer] = run_peer(py, peer, c, work, grad=c.get("peer_grad", True))
            ref = peer_res.get("imitation", {}).get("out")
            jax_res = {}
            for dt in c["dtypes"]:
                spec = {k: c[k] for k in ("kind", "size", "horizon", "reps") if k in c}
                spec.update(
                    dtype=dt,
                    ref=ref,
                    batch=c.get("batch", 0),
                    num_actions=c.get("num_actions", 4),
                    warmup=c.get("warmup", 1),
                )
                jax_res[dt] = spawn_jax_case(spec)
            # the machine is shared: keep the best copy bandwidth seen so far as its limit
            bw = max(bw, pc.memcpy_bandwidth())
            fastest = min((r["pass_s"] for r in peer_res.values() if "pass_s" in r), default=None)
            nbytes = pc.pass_bytes(m0, c["horizon"], 8) * (c.get("batch") or 1)
            base = dict(case=label, S=c["num_states"], A=m0.num_actions, T=c["horizon"], N=c.get("batch") or 1)
            for peer, r in peer_res.items():
                row = dict(base, impl=peer, dtype="float64")
                if "error" in r:
                    row["note"] = "error: " + r["error"].splitlines()[-1][:80]
                else:
                    row.update(
                        pass_=pc.fmt_time(r["pass_s"]),
                        cpu=pc.fmt_time(r.get("pass_cpu_s")),
                        grad=pc.fmt_time(r.get("grad_s")),
                        rss=pc.fmt_bytes(r["maxrss_bytes"]),
                        bw=f"{nbytes / r['pass_s'] / bw:.0%}",
                        speedup="1x" if r["pass_s"] == fastest else f"{fastest / r['pass_s']:.2f}x",
                    )
                rows.append(row)
            for dt, r in jax_res.items():
                row = dict(base, impl="maxent_jax", dtype=dt)
                if "error" in r:
                    row["note"] = "error: " + r["error"].splitlines()[-1][:100]
                else:
                    isz = 8 if dt == "float64" else 4
                    nb = pc.pass_bytes(m0, c["horizon"], isz) * (c.get("batch") or 1)
                    row.update(
                        compile=f"{r['pass_compile_s']:.2f}/{r.get('grad_compile_s', float('nan')):.2f} s",
                        pass_=pc.fmt_time(r["pass_s"]),
                        cpu=pc.fmt_time(r["pass_cpu_s"]),
                        grad=pc.fmt_time(r.get("grad_s")),
                        rss=pc.fmt_bytes(r["maxrss_bytes"]),
                        bw=f"{nb / r['pass_s'] / bw:.0%}",
                        exp=f"{r['exp_bound_s'] / r['pass_cpu_s']:.2f}",
                        check=f"{r['ref']} {r['max_abs_err']:.1e}",
                    )
                    if fastest:
                        x = fastest / r["pass_s"]
                        row["speedup"] = f"{x:.0f}x" if x >= 10 else f"{x:.1f}x"
                rows.append(row)
            records.append(dict(case=c, peers=peer_res, jax=jax_res))
            last = rows[-(len(peer_res) + len(jax_res)) :]
            for rr in last:
                print("  ", {k: v for k, v in rr.items()}, flush=True)
    print(
        f"\n# total wall time {time.perf_counter() - t_start:.0f} s; memcpy bandwidth {bw_start / 1e9:.1f} GB/s "
        f"at start, best {bw / 1e9:.1f} GB/s over the run (BW frac of a case uses the best measured up to "
        f"it); {pc.load_note()}"
    )
    cols = [
        ("case", "case"),
        ("S", "S"),
        ("A", "A"),
        ("T", "T"),
        ("N", "N"),
        ("impl", "impl"),
        ("dtype", "dtype"),
        ("compile", "compile pass/grad"),
        ("pass_", "pass"),
        ("cpu", "pass CPU"),
        ("grad", "grad"),
        ("speedup", "pass speed-up vs fastest peer"),
        ("bw", "BW frac"),
        ("exp", "exp bound / pass CPU"),
        ("rss", "peak RSS"),
        ("check", "check (max abs err)"),
        ("note", "note"),
    ]
    pc.print_table(rows, cols)
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    pc.dump_json(dict(bandwidth=bw, profile=profile, rows=rows, records=records), args.json)
    if args.plot is None:
        print("plot: not drawn (--only run; pass --plot FILE to draw one)")
        return 0
    try:
        plot(records, args.plot)
        print(f"plot: {os.path.relpath(args.plot, ROOT)}")
    except Exception as e:  # plotting must not lose the table
        print(f"plot failed: {e!r}", file=sys.stderr)
    return 0


def plot(records, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    kinds = [
        ("sparse", "(a) random sparse, 4 successors"),
        ("grid", "(b) gridworld (slip 0.1)"),
        ("dense", "(c) fully dense"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    for ax, (kind, title) in zip(axes, kinds):
        series = {}
        for rec in records:
            c = rec["case"]
            if c["kind"] != kind or c.get("batch") or c.get("memory") or c["horizon"] != 50:
                continue
            for peer, r in rec["peers"].items():
                if "pass_s" in r:
                    series.setdefault(f"{peer} (dense, float64)", []).append((c["num_states"], r["pass_s"]))
            for dt, r in rec["jax"].items():
                if "pass_s" in r:
                    form = "sparse" if kind != "dense" else "dense"
                    series.setdefault(f"maxent_jax ({form}, {dt})", []).append((c["num_states"], r["pass_s"]))
        for name, pts in sorted(series.items()):
            pts.sort()
            ax.loglog([p[0] for p in pts], [p[1] for p in pts], "o-", label=name)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(title + ", T = 50")
        ax.set_xlabel("number of states S")
        ax.set_ylabel("backward + forward pass [s]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
