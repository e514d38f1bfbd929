#!/usr/bin/env python3
"""Solve Keel's MPC QP (JSON from `examples/mpc_problem.rs`, its condensed form) with SciPy's
SLSQP and compare it with Keel's solution and solve time (the active-set solver, cold, timed in
Rust).

Usage: mpc_slsqp.py problem.json [--repeats 20] [--no-finite-differences]

The QP is  min ½xᵀPx + qᵀx (+ constant)  s.t.  A·x ≤ b.  SLSQP is timed twice: with the
analytic gradient and constraint Jacobian, and as SciPy runs it when given none
(finite-difference gradients).
Python balance MPCs that use SLSQP often pose a different problem (a three-state ZMP-input
model with gravity on the jerk row, box bounds only), whose model is inconsistent
(docs/models.md), so only Keel's QP is compared.
"""

import argparse
import json
import statistics
import sys
import time

import numpy as np
from scipy.optimize import minimize


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("problem")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-finite-differences", action="store_true")
    args = ap.parse_args()
    with open(args.problem) as f:
        d = json.load(f)
    qp = d["dense"]
    P = np.array(qp["P"])
    q = np.array(qp["q"])
    A = np.array(qp["A"])
    b = np.array(qp["b"])
    keel = d["keel"]["active-set"]
    x_cl = np.array(keel["x"])
    obj_cl = float(keel["objective"]) - float(qp["constant"])

    def fun(x):
        return 0.5 * x @ P @ x + q @ x

    def jac(x):
        return P @ x + q

    variants = {
        "analytic jac": dict(
            jac=jac,
            constraints=[{"type": "ineq", "fun": lambda x: b - A @ x, "jac": lambda x: -A}],
        ),
    }
    if not args.no_finite_differences:
        variants["numeric jac (finite differences)"] = dict(
            constraints=[{"type": "ineq", "fun": lambda x: b - A @ x}],
        )
    x0 = np.zeros_like(q)
    rows = []
    ok = True
    for name, kw in variants.items():
        times = []
        res = None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = minimize(fun, x0, method="SLSQP", options={"maxiter": 500, "ftol": 1e-12}, **kw)
            times.append(time.perf_counter() - t0)
        obj = fun(res.x)
        viol = float(np.max(A @ res.x - b))
        dx = float(np.max(np.abs(res.x - x_cl)))
        agree = res.success and abs(obj - obj_cl) < 1e-6 * (1 + abs(obj_cl)) and viol < 1e-6
        ok = ok and (agree or name != "analytic jac")
        rows.append((name, statistics.median(times), obj - obj_cl, dx, viol, res.nit, res.success))
    t_cl = float(keel["solve_time_cold_s"])
    print(f"Keel MPC QP, {d['problem']}, horizon {d['horizon']} ({qp['n_variables']} variables, "
          f"{qp['n_inequalities']} inequalities), {args.repeats} SLSQP solves each")
    print(f"{'solver':<40} {'median':>10} {'ratio':>8} {'Δobjective':>12} {'max|Δx|':>10} "
          f"{'max viol':>10} {'iter':>5}")
    print(f"{'Keel active-set (cold, Rust)':<40} {t_cl * 1e3:>8.3f}ms {1.0:>8.2f} {0.0:>12.2e} "
          f"{0.0:>10.2e} {'':>10} {keel['iterations_cold']:>5}")
    for name, t, dobj, dx, viol, nit, success in rows:
        flag = "" if success else "  (not converged)"
        print(f"{'SLSQP ' + name:<40} {t * 1e3:>8.3f}ms {t / t_cl:>8.2f} {dobj:>12.2e} "
              f"{dx:>10.2e} {viol:>10.2e} {nit:>5}{flag}")
    if not ok:
        print("SLSQP (analytic jac) does not agree with Keel", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
