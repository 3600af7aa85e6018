#!/usr/bin/env python
"""Benchmark the trajectory experiment's SVGD runs and the cost split of one step.

Three parts, all in one run:

1. Per method (Q/p x AL/QP, hybrid, kernel off; the experiment's STUDY_RULE options), from
   the same initial particles and for the same fixed budget of gradient steps: wall time,
   steps, time per step, and the status.
   Methods are interleaved over ``--repeats`` rounds (A B C .. A B C ..) so load drift on the
   shared machine hits all alike; the median is reported.
2. The per-step cost split: the Stein part (``RBFKernel()(X)`` + ``stein_direction``) against
   the constraint/cost evaluation ``ProgramAdapter(prog).evaluate(X, gradients=True)``, for
   the vectorised clearance evaluator (``make_trajectory_problem(vectorized=True)``) and the
   per-particle AutoDiff path (``vectorized=False``: Drake evaluates the Python function on
   AutoDiffXd, one particle at a time), and the Gauss-Newton metric's batched (n, d, d)
   build and solve. All are timed interleaved.
3. One whole Q/AL run with the vectorised and with the AutoDiff problem, interleaved.
4. With ``--prototype-trials N``: the step-count study (Q/p x AL/QP, N seeds) with the core
   as is and with a prototype of a proposed driver change, interleaved. The driver's inner
   loop counts a quiet step only if the step size is at least ``collapsed_step_ratio`` (1e-2)
   times the *largest step of the whole run*; as the penalty grows the line search's step
   legitimately shrinks by the same factor, so after a few outer iterations no step counts
   as quiet and every inner loop runs to ``inner_max_steps``. The prototype sets the ratio to
   0 for the run (the proposed fix resets the reference per inner loop) by passing the
   stopping part ``DisplacementTest(collapsed_step_ratio=0.0)``.

Usage::

    python bench/bench_trajectory.py [--n 20] [--waypoints 20] [--steps 100] [--repeats 3]
                                     [--json bench/results/trajectory.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from drake_svgd import SvgdSolver
from drake_svgd.experiments.trajectory import (
    SVGD_METHODS,
    _svgd_options,
    initial_particles,
    scaled_preconditioner,
)
from drake_svgd.problems.trajectory import make_trajectory_problem
from drake_svgd.program import ProgramAdapter
from drake_svgd.stein.kernels import RBFKernel, stein_direction
from drake_svgd.stein.stopping import DisplacementTest


def _options(method, formulation, kernel, steps, P, alpha, problem=None):
    """Session 1's runs (P, default rule); with ``problem`` the experiment's STUDY_RULE run."""
    return _svgd_options(method, formulation, kernel, alpha, steps,
                         None if problem is not None else P, problem=problem)


def bench_methods(problem, X0, steps, repeats, alpha):
    """Every method with the STUDY_RULE options (hybrid: its default run) for ``steps`` steps."""
    P = scaled_preconditioner(problem)
    times = {label: [] for label, *_ in SVGD_METHODS}
    info = {}
    for _ in range(repeats):
        for label, method, formulation, kernel in SVGD_METHODS:
            r = SvgdSolver().Solve(problem.prog, X0, _options(
                method, formulation, kernel, steps, P, alpha, problem=problem))
            times[label].append(r.wall_time)
            info[label] = (r.num_gradient_steps, r.status.value, r.num_evaluations)
    rows = []
    for label, ts in times.items():
        steps_done, status, evals = info[label]
        t = float(np.median(ts))
        rows.append({"method": label, "wall_time": t, "gradient_steps": steps_done,
                     "ms_per_step": 1e3 * t / max(steps_done, 1),
                     "evaluations_per_step": evals / max(steps_done, 1), "status": status})
    return rows


def bench_split(problems, X, repeats, inner=5):
    kernel = RBFKernel()
    G = np.random.default_rng(1).standard_normal(X.shape)
    adapters = {name: ProgramAdapter(p.prog) for name, p in problems.items()}
    fns = {"stein (kernel + direction)": lambda: stein_direction(kernel(X), G),
           "clearance_batch alone (no adapter)": lambda: problems["vectorised"]
           .clearance_batch(X)}
    for name, a in adapters.items():
        fns[f"evaluate ({name})"] = (lambda a=a: a.evaluate(X, gradients=True))
    # The Gauss-Newton metric of STUDY_RULE: build M_i (n, d, d) and solve, Q method.
    from drake_svgd.stein.formulations import AugmentedLagrangian
    from drake_svgd.stein.preconditioners import gauss_newton_direction as _gauss_newton_direction
    E = adapters["vectorised"].evaluate(X, gradients=True)
    al = AugmentedLagrangian(initial_penalty=1e4)
    params = al.init(X.shape[0], E.equalities.shape[1], E.inequalities.shape[1])
    H = problems["vectorised"].acceleration_hessian()
    K = kernel(X).matrix
    fns["Gauss-Newton metric (M_i, batched solve)"] = lambda: _gauss_newton_direction(
        G, np.broadcast_to(1000.0 * H, (X.shape[0],) + H.shape), E.equality_jacobian,
        E.inequality_jacobian, al, params, E, K, True)
    best = {k: np.inf for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            for _ in range(inner):
                fn()
            best[k] = min(best[k], (time.perf_counter() - t) / inner)
    # Both evaluators must agree (same rows, same Jacobian).
    Ev = adapters["vectorised"].evaluate(X, gradients=True)
    Ea = adapters["AutoDiff"].evaluate(X, gradients=True)
    err = float(max(np.abs(Ev.inequalities - Ea.inequalities).max(),
                    np.abs(Ev.inequality_jacobian - Ea.inequality_jacobian).max()))
    return best, err


def bench_whole_run(problems, X0, steps, repeats, alpha):
    P = scaled_preconditioner(problems["vectorised"])
    times = {k: [] for k in problems}
    for _ in range(repeats):
        for name, p in problems.items():
            r = SvgdSolver().Solve(p.prog, X0, _options("Q", "augmented_lagrangian", "rbf",
                                                        steps, P, alpha))
            times[name].append(r.wall_time)
    return {k: float(np.median(v)) for k, v in times.items()}


def bench_prototype(problem, trials, steps, n, alpha):
    """Steps to convergence, core as is vs collapsed-step guard off (see part 4)."""
    from drake_svgd.experiments.trajectory import PERMUTATIONS
    P = scaled_preconditioner(problem)
    out = []
    for trial in range(trials):
        X0 = initial_particles(problem, n, 1000 + trial, "perturbed")
        for method, formulation in PERMUTATIONS:
            for variant in ("core", "prototype"):
                options = _options(method, formulation, "rbf", steps, P, alpha)
                if variant == "prototype":
                    options = options.replace(
                        stopping=DisplacementTest(collapsed_step_ratio=0.0))
                r = SvgdSolver().Solve(problem.prog, X0, options)
                feasible_at = next((h["gradient_steps"] for h in r.history
                                    if h["feasible_fraction"] == 1.0), None)
                out.append({"trial": trial, "method": method, "formulation": formulation,
                            "variant": variant, "status": r.status.value,
                            "steps": r.num_gradient_steps, "steps_to_feasible": feasible_at,
                            "max_violation": float(r.violations.max()),
                            "wall_time": r.wall_time})
                print(f"  trial {trial} {method} {formulation:21s} {variant:9s} "
                      f"{r.status.value:22s} {r.num_gradient_steps:5d} steps, max violation "
                      f"{r.violations.max():.1e}, {r.wall_time:.0f} s", flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20)
    parser.add_argument("--waypoints", type=int, default=20)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--alpha", type=float, default=1000.0)
    parser.add_argument("--json", default="bench/results/trajectory.json")
    parser.add_argument("--prototype-trials", type=int, default=0,
                        help="seeds of the core-vs-prototype step study (part 4; slow)")
    parser.add_argument("--prototype-steps", type=int, default=5000)
    parser.add_argument("--only-prototype", action="store_true", help="skip parts 1-3")
    args = parser.parse_args(argv)
    problems = {"vectorised": make_trajectory_problem(args.waypoints),
                "AutoDiff": make_trajectory_problem(args.waypoints, vectorized=False)}
    problem = problems["vectorised"]
    X0 = initial_particles(problem, args.n, 0, "perturbed")
    load = os.getloadavg()[0]
    print(f"trajectory bench: n = {args.n}, T = {args.waypoints} (d = {problem.num_vars}, "
          f"{problem.num_clearance_rows} clearance rows), {args.steps} steps per run, "
          f"median of {args.repeats}, load {load:.1f}\n")

    if args.only_prototype:
        proto = bench_prototype(problem, args.prototype_trials, args.prototype_steps, args.n,
                                args.alpha)
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"n": args.n, "alpha": args.alpha, "load": load,
                                   "prototype": proto}, indent=2))
        print(f"json: {out}")
        return 0
    rows = bench_methods(problem, X0, args.steps, args.repeats, args.alpha)
    print("| method | steps | wall [s] | ms / step | evaluations / step | status |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['gradient_steps']} | {r['wall_time']:.2f} | "
              f"{r['ms_per_step']:.1f} | {r['evaluations_per_step']:.1f} | {r['status']} |")

    split, err = bench_split(problems, X0, max(args.repeats, 5))
    stein = split["stein (kernel + direction)"]
    print(f"\nPer-step parts at n = {args.n} (best of {max(args.repeats, 5)}; vectorised vs "
          f"AutoDiff max |difference| {err:.1e}):\n")
    print("| part | ms | x stein part |")
    print("|---|---|---|")
    for k, t in split.items():
        print(f"| {k} | {1e3 * t:.2f} | {t / stein:.1f} |")
    print(f"\nAutoDiff / vectorised evaluation: "
          f"{split['evaluate (AutoDiff)'] / split['evaluate (vectorised)']:.0f}x")

    whole = bench_whole_run(problems, X0, args.steps, args.repeats, args.alpha)
    print(f"\nWhole Q/AL run, {args.steps} steps: vectorised {whole['vectorised']:.2f} s, "
          f"AutoDiff {whole['AutoDiff']:.2f} s "
          f"({whole['AutoDiff'] / whole['vectorised']:.1f}x)")

    proto = None
    if args.prototype_trials:
        print("\nStep study, core vs prototype (collapsed-step guard off):")
        proto = bench_prototype(problem, args.prototype_trials, args.prototype_steps, args.n,
                                args.alpha)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "prototype": proto, "n": args.n, "waypoints": args.waypoints, "steps": args.steps,
        "repeats": args.repeats, "alpha": args.alpha, "load": load,
        "machine": platform.platform(), "methods": rows,
        "split_seconds": split, "vectorised_vs_autodiff_max_diff": err,
        "whole_run_seconds": whole}, indent=2))
    print(f"\njson: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
