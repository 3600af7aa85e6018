#!/usr/bin/env python
"""Peak memory of one ``SvgdSolver().Solve`` on programs with many constraint rows.

Each case is a program with ``d`` variables, a quadratic cost and ``m`` linear constraint
rows over all variables, solved with the default options (``num_particles``, ``alpha``,
``seed`` only, plus a short ``max_steps`` budget: the peak is reached in the first steps)
from feasible initial particles.
Linear rows only: the constraint Jacobians are one (rows, d) matrix broadcast over the
particles. With a nonlinear row they are dense (n, rows, d) arrays, and the peak is set by
how many such arrays are alive at once. Cases:

* ``one binding``: one ``AddLinearConstraint(A (m x d), lb, ub, x)``, every row two-sided;
* ``several bindings``: the same rows split over 10 bindings;
* ``one-sided``: one binding, ``A x <= ub`` only;
* ``plus a nonlinear row``: one binding and one Python constraint ``|x|^2 <= 4 d``: the
  Jacobians vary by particle, so they are dense (n, rows, d) arrays.

Every case runs in its own subprocess; reported are the ``tracemalloc`` peak of the Solve
(numpy's allocations are traced) and the process's max RSS, with the size of one dense
(n, m_g, d) inequality Jacobian for scale.

Usage::

    python bench/bench_memory.py [--n 200] [--d 100] [--m 1000] [--steps 5]
                                 [--json bench/results/memory.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from typing import Dict, List

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

from bench.reporting import write_json  # noqa: E402

CASES = ("one binding", "several bindings", "one-sided", "plus a nonlinear row")


def build_program(case: str, d: int, m: int, seed: int = 0):
    """The case's MathematicalProgram: 0.5 |x|^2 and ``m`` rows of a random A x in [lb, ub]."""
    import numpy as np
    from pydrake.solvers import MathematicalProgram

    rng = np.random.default_rng(seed)
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(d, "x")
    prog.AddQuadraticCost(np.eye(d), np.zeros(d), x)
    A = rng.normal(size=(m, d)) / np.sqrt(d)
    lb, ub = -np.ones(m) - rng.uniform(size=m), np.ones(m) + rng.uniform(size=m)
    if case in ("one binding", "plus a nonlinear row"):
        prog.AddLinearConstraint(A, lb, ub, x)
        if case == "plus a nonlinear row":
            prog.AddConstraint(lambda v: [v @ v], [-np.inf], [4.0 * d], x)
    elif case == "several bindings":
        for rows in np.array_split(np.arange(m), 10):
            prog.AddLinearConstraint(A[rows], lb[rows], ub[rows], x)
    elif case == "one-sided":
        prog.AddLinearConstraint(A, np.full(m, -np.inf), ub, x)
    else:
        raise ValueError(f"`case` must be one of {CASES}, got {case!r}")
    return prog


def measure(case: str, n: int, d: int, m: int, steps: int) -> Dict[str, float]:
    """Run one Solve here and return its tracemalloc peak and this process's max RSS."""
    import resource
    import time
    import tracemalloc

    import numpy as np

    from drake_svgd import SvgdOptions, SvgdSolver

    prog = build_program(case, d, m)
    # Feasible initial particles (|A x| ~ 0.1 against bounds beyond 1): the peak is the SVGD
    # phase's and the finish's, not the restoration of a feasible start.
    X0 = 0.1 * np.random.default_rng(1).normal(size=(n, d))
    options = SvgdOptions(num_particles=n, alpha=1.0, seed=0, max_steps=steps)
    tracemalloc.start()
    start = time.perf_counter()
    result = SvgdSolver().Solve(prog, X0, options)
    seconds = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rows = {"one-sided": m, "plus a nonlinear row": 2 * m + 1}.get(case, 2 * m)
    return {"case": case, "n": n, "d": d, "m": m, "inequality_rows": rows, "steps": steps,
            "peak_mb": peak / 1e6, "max_rss_mb": rss_kb / 1e3,
            "dense_jacobian_mb": n * rows * d * 8 / 1e6, "seconds": seconds,
            "max_violation": float(np.max(result.violations))}


def run_case(case: str, n: int, d: int, m: int, steps: int) -> Dict[str, float]:
    """:func:`measure` in a fresh subprocess, so one case's peak never includes another's."""
    code = (f"import json, sys; sys.path.insert(0, {ROOT!r}); sys.path.insert(0, {HERE!r}); "
            f"import bench_memory; print(json.dumps(bench_memory.measure({case!r}, {n}, {d}, "
            f"{m}, {steps})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="particles")
    ap.add_argument("--d", type=int, default=100, help="decision variables")
    ap.add_argument("--m", type=int, default=1000, help="constraint rows")
    ap.add_argument("--steps", type=int, default=5, help="max_steps of the Solve")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args(argv)
    rows: List[Dict[str, float]] = [run_case(c, args.n, args.d, args.m, args.steps)
                                    for c in args.cases]
    header = (f"{'case':<21} {'rows':>6} {'peak MB':>9} {'max RSS MB':>11} "
              f"{'one dense Jg MB':>16} {'peak / Jg':>10} {'s':>6}")
    print(f"n = {args.n}, d = {args.d}, m = {args.m}, max_steps = {args.steps}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['case']:<21} {r['inequality_rows']:>6} {r['peak_mb']:>9.1f} "
              f"{r['max_rss_mb']:>11.1f} {r['dense_jacobian_mb']:>16.1f} "
              f"{r['peak_mb'] / r['dense_jacobian_mb']:>10.2f} {r['seconds']:>6.1f}")
    if args.json:
        write_json(args.json, {"platform": platform.platform(),
                               "python": platform.python_version(), "args": vars(args),
                               "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
