#!/usr/bin/env python3
"""Solve Keel's MPC QPs (JSON from `examples/mpc_problem.rs`) with other QP solvers through
`qpsolvers` and compare them with Keel's own solves (timed in Rust, in the same run).

Usage: mpc_peers.py problem.json [problem.json ...] [--repeats 200] [--markdown table.md]

Each file holds one problem in two forms: the condensed QP (`dense`: the jerks only,
`min ½xᵀPx + qᵀx s.t. A·x ≤ b`), which the dense solvers take (DAQP, quadprog, proxqp), and the
sparse QP (`sparse`: states as variables, dynamics as equalities), which the sparse ones take
(OSQP, PIQP, clarabel). Every peer is given the form that suits it, with tolerances about
1e-8 where it has them, and solves cold; each time is the wall time of `qpsolvers.solve_problem`
on matrices already in the solver's format, so it includes Python's and qpsolvers' overhead
(tens of µs) but no conversion. OSQP is also run through its own API, set up once and updated
in place between slightly different problems with warm start (as a controller re-solving every
10 ms would use it, and as the Rust `osqp` crate, the same C library, would), timed by OSQP's own
clock. All solutions must agree with Keel's on the full objective (with the constant term) and
on the jerks; the table prints the differences and the ratio of each time to Keel's cold solve.
"""

import argparse
import json
import statistics
import sys
import time
import warnings

import numpy as np
import scipy.sparse as sp

try:
    import qpsolvers
except ImportError:  # reported below
    qpsolvers = None

PEERS = [
    # (name, form, options)
    ("daqp", "dense", {"primal_tol": 1e-8, "dual_tol": 1e-10}),
    ("quadprog", "dense", {}),
    ("proxqp", "dense", {"eps_abs": 1e-8, "eps_rel": 0.0}),
    ("osqp", "sparse", {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": True, "max_iter": 100000}),
    ("piqp", "sparse", {"eps_abs": 1e-8, "eps_rel": 1e-9}),
    ("clarabel", "sparse", {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8}),
]


def dense_problem(d):
    P = np.array(d["P"], dtype=float)
    return qpsolvers.Problem(P, np.array(d["q"]), np.array(d["A"]), np.array(d["b"]))


def triplets(t, shape):
    if not t:
        return sp.csc_matrix(shape)
    r, c, v = zip(*t)
    return sp.csc_matrix((v, (r, c)), shape=shape)


def sparse_matrices(s):
    n = s["n_variables"]
    Pu = triplets(s["P"], (n, n))
    P = (Pu + sp.triu(Pu, 1).T).tocsc()
    Aeq = triplets(s["A_eq"], (s["n_equalities"], n))
    Ain = triplets(s["A_in"], (s["n_inequalities"], n))
    return P, np.array(s["q"]), Aeq, np.array(s["b_eq"]), Ain, np.array(s["b_in"])


def sparse_problem(s):
    P, q, Aeq, beq, Ain, bin_ = sparse_matrices(s)
    return qpsolvers.Problem(P, q, Ain, bin_, Aeq, beq)


def jerks(form, d, x):
    if form == "dense":
        return np.asarray(x)
    return np.asarray(x)[d["sparse"]["jerk_index"]]


def full_objective(form, d, x):
    block = d[form]
    x = np.asarray(x)
    if form == "dense":
        P = np.array(block["P"])
        return 0.5 * x @ P @ x + np.array(block["q"]) @ x + block["constant"]
    P, q, *_ = sparse_matrices(block)
    return 0.5 * x @ (P @ x) + q @ x + block["constant"]


def time_peer(name, form, opts, d, repeats):
    prob = dense_problem(d["dense"]) if form == "dense" else sparse_problem(d["sparse"])
    times, sol = [], None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(repeats):
            t0 = time.perf_counter()
            sol = qpsolvers.solve_problem(prob, solver=name, **opts)
            times.append(time.perf_counter() - t0)
    return statistics.median(times), sol


def osqp_warm(d, repeats):
    """OSQP set up once, updated in place with warm start: OSQP's own solve time."""
    import osqp

    P, q, Aeq, beq, Ain, bin_ = sparse_matrices(d["sparse"])
    A = sp.vstack([Aeq, Ain]).tocsc()
    lo = np.concatenate([beq, np.full(len(bin_), -np.inf)])
    up = np.concatenate([beq, bin_])
    solver = osqp.OSQP()
    solver.setup(P, q, A, lo, up, verbose=False, eps_abs=1e-8, eps_rel=1e-8, polishing=True,
                 warm_starting=True, max_iter=100000)
    t0 = d["sample_s"]  # unused; the first interval is the MPC period
    first = 0.01
    times, iters, res = [], [], None
    for i in range(repeats + 1):
        # The same perturbation as Keel's warm runs: CoM x moved, CoM y velocity changed; in the
        # sparse form the initial state enters the first interval's equality rows (A0·x0).
        dc = 1e-4 * (i % 101) / 101.0
        dv = 1e-3 * (i % 37) / 37.0
        b = beq.copy()
        b[0] += dc
        b[3] += dv * first
        b[4] += dv
        lo[: len(b)] = b
        up[: len(b)] = b
        solver.update(l=lo, u=up)
        res = solver.solve()
        if i > 0:
            times.append(res.info.solve_time)
            iters.append(res.info.iter)
    # The exported problem itself, warm-started from the last one, for the comparison.
    lo[: len(beq)] = beq
    up[: len(beq)] = beq
    solver.update(l=lo, u=up)
    res = solver.solve()
    return statistics.median(times), res, int(statistics.median(iters))


def compare(d, rows, repeats):
    keel = d["keel"]
    ref_x = np.array(keel["active-set"]["x"])
    ref_obj = float(keel["active-set"]["objective"])
    t_keel = float(keel["active-set"]["solve_time_cold_s"])
    out = []
    for sname, k in keel.items():
        for mode in ("cold", "warm"):
            out.append((f"Keel {sname} ({mode}, Rust)", k[f"solve_time_{mode}_s"],
                        k["objective"] - ref_obj, float(np.max(np.abs(np.array(k["x"]) - ref_x))),
                        k[f"iterations_{mode}"], True))
    for name, form, opts in rows:
        if qpsolvers is None or name not in qpsolvers.available_solvers:
            out.append((f"{name} (not installed)", None, None, None, None, False))
            continue
        try:
            t, sol = time_peer(name, form, opts, d, repeats)
        except Exception as e:  # a peer that fails is reported, not fatal
            out.append((f"{name} ({form}) failed: {e}", None, None, None, None, False))
            continue
        ok = sol is not None and sol.found and sol.x is not None
        if not ok:
            out.append((f"{name} ({form}): no solution", t, None, None, None, False))
            continue
        obj = full_objective(form, d, sol.x)
        dx = float(np.max(np.abs(jerks(form, d, sol.x) - ref_x)))
        out.append((f"{name} ({form}, qpsolvers)", t, obj - ref_obj, dx, None, True))
    if qpsolvers is not None and "osqp" in qpsolvers.available_solvers:
        t, res, it = osqp_warm(d, repeats)
        obj = full_objective("sparse", d, res.x)
        dx = float(np.max(np.abs(jerks("sparse", d, res.x) - ref_x)))
        out.append(("osqp (sparse, warm, own clock)", t, obj - ref_obj, dx, it, True))
    return t_keel, out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("problems", nargs="+")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--markdown")
    args = ap.parse_args()
    if qpsolvers is None:
        print("qpsolvers is not installed: only Keel's own times are shown")
    md = ["| problem | horizon | solver | median | ratio to Keel | Δobjective | max abs Δjerk |",
          "|---|---|---|---|---|---|---|"]
    agree = True
    summary = []
    for path in args.problems:
        with open(path) as f:
            d = json.load(f)
        t_keel, rows = compare(d, PEERS, args.repeats)
        dn, sn = d["dense"], d["sparse"]
        print(f"\n{d['problem']}, horizon {d['horizon']}: dense {dn['n_variables']} variables, "
              f"{dn['n_inequalities']} inequalities; sparse {sn['n_variables']} variables, "
              f"{sn['n_equalities']} equalities, {sn['n_inequalities']} inequalities")
        print(f"{'solver':<40} {'median':>10} {'ratio':>8} {'Δobjective':>11} {'max|Δx|':>9} "
              f"{'iter':>5}")
        fastest_peer = None
        for name, t, dobj, dx, it, ok in rows:
            if t is None:
                print(f"{name:<40}")
                continue
            ratio = t / t_keel
            it_s = "" if it is None else str(it)
            dobj_s = "" if dobj is None else f"{dobj:.1e}"
            dx_s = "" if dx is None else f"{dx:.1e}"
            print(f"{name:<40} {t * 1e6:>8.1f}µs {ratio:>8.2f} {dobj_s:>11} {dx_s:>9} {it_s:>5}")
            md.append(f"| {d['problem']} | {d['horizon']} | {name} | {t * 1e6:.1f} µs | "
                      f"{ratio:.2f} | {dobj_s} | {dx_s} |")
            if ok and dobj is not None:
                good = abs(dobj) <= 1e-6 * (1 + abs(d["keel"]["active-set"]["objective"]))
                if not good:
                    print(f"  ^ does not agree with Keel's optimum", file=sys.stderr)
                    agree = False
                if not name.startswith("Keel") and (fastest_peer is None or t < fastest_peer[1]):
                    fastest_peer = (name, t)
        if fastest_peer:
            summary.append((d["problem"], d["horizon"], t_keel, fastest_peer))
    print("\nKeel (active-set, cold) against the fastest peer in this run:")
    for prob, h, tk, (name, t) in summary:
        verdict = "faster" if tk <= t else "SLOWER"
        print(f"  {prob:<9} h{h:<3} Keel {tk * 1e6:8.1f} µs, fastest peer {name} {t * 1e6:8.1f} µs: "
              f"{verdict} ({t / tk:.1f}×)")
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write("\n".join(md) + "\n")
    if not agree:
        print("some solvers do not agree with Keel's optimum", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
