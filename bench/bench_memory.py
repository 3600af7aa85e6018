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

The second table is the memory of the metric at many particles or many variables, where
an (n, n) kernel matrix or (n, d, d) blocks would be gigabytes: a default Solve of the same
kind of program (quadratic cost, ``--metric-m`` rows; ``nonlinear``: one of them
``|x|^2 <= 4 d``, an expression, so the Jacobians vary by particle) at n = 20000, d = 10 and
n = 2000, d = 300 (the nonlinear one at d = 300 with ``--full``: its kernel-averaged
(d, d) blocks are n^2 d^2 work, minutes), with the size the (n, n) matrix and one (n, d, d)
array would have. Beside it, one default step at n = 2000, d = 7 (the program with the
nonlinear row), best of ``--repeats``: the time the metric's tiles and blocks cost.

Usage::

    python bench/bench_memory.py [--n 200] [--d 100] [--m 1000] [--steps 5] [--full]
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
#: (n, d, nonlinear) of the metric's memory rows; the last one only with --full.
METRIC_CASES = ((20000, 10, False), (20000, 10, True), (2000, 300, False))
METRIC_FULL = ((2000, 300, True),)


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


def _measured_solve(prog, X0, options):
    """One Solve here: the result, its wall seconds, the tracemalloc peak (bytes) and the
    process's max RSS (kB)."""
    import resource
    import time
    import tracemalloc

    from drake_svgd import SvgdSolver

    tracemalloc.start()
    start = time.perf_counter()
    result = SvgdSolver().Solve(prog, X0, options)
    seconds = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return result, seconds, peak, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def measure(case: str, n: int, d: int, m: int, steps: int) -> Dict[str, float]:
    """Run one Solve here and return its tracemalloc peak and this process's max RSS."""
    import numpy as np

    from drake_svgd import SvgdOptions

    prog = build_program(case, d, m)
    # Feasible initial particles (|A x| ~ 0.1 against bounds beyond 1): the peak is the SVGD
    # phase's and the finish's, not the restoration of a feasible start.
    X0 = 0.1 * np.random.default_rng(1).normal(size=(n, d))
    options = SvgdOptions(num_particles=n, alpha=1.0, seed=0, max_steps=steps)
    result, seconds, peak, rss_kb = _measured_solve(prog, X0, options)
    rows = {"one-sided": m, "plus a nonlinear row": 2 * m + 1}.get(case, 2 * m)
    return {"case": case, "n": n, "d": d, "m": m, "inequality_rows": rows, "steps": steps,
            "peak_mb": peak / 1e6, "max_rss_mb": rss_kb / 1e3,
            "dense_jacobian_mb": n * rows * d * 8 / 1e6, "seconds": seconds,
            "max_violation": float(np.max(result.violations))}


def metric_program(d: int, m: int, nonlinear: bool, seed: int = 0):
    """0.5 |x|^2, ``m`` random linear rows ``A x`` in [lb, ub] and, with ``nonlinear``, the
    expression ``|x|^2 <= 4 d`` (compiled: the Jacobians then vary by particle)."""
    import numpy as np
    from pydrake.solvers import MathematicalProgram

    rng = np.random.default_rng(seed)
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(d, "x")
    prog.AddQuadraticCost(np.eye(d), np.zeros(d), x)
    A = rng.normal(size=(m, d)) / np.sqrt(d)
    prog.AddLinearConstraint(A, -np.ones(m) - rng.uniform(size=m),
                             np.ones(m) + rng.uniform(size=m), x)
    if nonlinear:
        prog.AddConstraint(x.dot(x) <= 4.0 * d)
    return prog


def measure_metric(n: int, d: int, m: int, nonlinear: bool, steps: int) -> Dict[str, float]:
    """One default Solve of :func:`metric_program` here: its peaks, from spread feasible
    particles (most inside, a tenth just outside the rows, so the penalty's curvature is
    in the metric)."""
    import numpy as np

    from drake_svgd import SvgdOptions

    prog = metric_program(d, m, nonlinear)
    X0 = 0.3 * np.random.default_rng(1).normal(size=(n, d))
    X0[::10] *= 8.0
    options = SvgdOptions(num_particles=n, alpha=1.0, seed=0, max_steps=steps)
    result, seconds, peak, rss_kb = _measured_solve(prog, X0, options)
    return {"case": "metric" + (", nonlinear row" if nonlinear else ", linear rows"), "n": n,
            "d": d, "m": m, "steps": int(result.num_gradient_steps), "peak_mb": peak / 1e6,
            "max_rss_mb": rss_kb / 1e3, "kernel_matrix_mb": n * n * 8 / 1e6,
            "blocks_mb": n * d * d * 8 / 1e6, "seconds": seconds}


def step_seconds(n: int = 2000, d: int = 7, m: int = 20, repeats: int = 5) -> float:
    """One default step (the SVGD loop's, its trials' evaluations included) on
    :func:`metric_program` with the nonlinear row, at spread particles; best of
    ``repeats``."""
    import numpy as np

    from bench.reporting import best_time
    from drake_svgd.program import ProgramAdapter
    from drake_svgd.stein.drivers import build_step, init
    from drake_svgd.stein.methods import RECIPES, for_problem

    adapter = ProgramAdapter(metric_program(d, m, True))
    X = 0.3 * np.random.default_rng(1).normal(size=(n, d))
    X[::10] *= 8.0
    parts = for_problem(RECIPES["hybrid"], adapter).parts(1.0)
    state, run_, _ = init(adapter, X, parts, 1.0)
    step = build_step(run_)
    return best_time(lambda: step(state), repeats)


def _in_subprocess(call: str) -> Dict:
    code = (f"import json, sys; sys.path.insert(0, {ROOT!r}); sys.path.insert(0, {HERE!r}); "
            f"import bench_memory; print(json.dumps(bench_memory.{call}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_case(case: str, n: int, d: int, m: int, steps: int) -> Dict[str, float]:
    """:func:`measure` in a fresh subprocess, so one case's peak never includes another's."""
    return _in_subprocess(f"measure({case!r}, {n}, {d}, {m}, {steps})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="particles")
    ap.add_argument("--d", type=int, default=100, help="decision variables")
    ap.add_argument("--m", type=int, default=1000, help="constraint rows")
    ap.add_argument("--steps", type=int, default=5, help="max_steps of the Solve")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--metric-m", type=int, default=20, help="rows of the metric cases")
    ap.add_argument("--metric-steps", type=int, default=2,
                    help="max_steps of the metric cases")
    ap.add_argument("--repeats", type=int, default=5, help="best of, for the step time")
    ap.add_argument("--full", action="store_true",
                    help="add the nonlinear metric case at d = 300 (minutes)")
    ap.add_argument("--skip-metric", action="store_true", help="constraint-row cases only")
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
    metric_rows: List[Dict[str, float]] = []
    step = None
    if not args.skip_metric:
        for n, d, nonlinear in METRIC_CASES + (METRIC_FULL if args.full else ()):
            metric_rows.append(_in_subprocess(
                f"measure_metric({n}, {d}, {args.metric_m}, {nonlinear}, "
                f"{args.metric_steps})"))
        step = _in_subprocess(f"step_seconds(repeats={args.repeats})")
        header = (f"{'metric case':<26} {'n':>6} {'d':>4} {'max RSS MB':>11} {'peak MB':>9} "
                  f"{'(n, n) MB':>10} {'(n, d, d) MB':>13} {'steps':>6} {'s':>7}")
        print(f"\n{header}\n" + "-" * len(header))
        for r in metric_rows:
            print(f"{r['case']:<26} {r['n']:>6} {r['d']:>4} {r['max_rss_mb']:>11.0f} "
                  f"{r['peak_mb']:>9.0f} {r['kernel_matrix_mb']:>10.0f} "
                  f"{r['blocks_mb']:>13.0f} {r['steps']:>6} {r['seconds']:>7.1f}")
        print(f"one default step, n = 2000, d = 7 (nonlinear row): {1e3 * step:.1f} ms "
              f"(best of {args.repeats}); 1-min load {os.getloadavg()[0]:.1f}")
    if args.json:
        write_json(args.json, {"platform": platform.platform(),
                               "python": platform.python_version(), "args": vars(args),
                               "rows": rows, "metric_rows": metric_rows,
                               "step_seconds_2000_7": step})
    return 0


if __name__ == "__main__":
    sys.exit(main())
