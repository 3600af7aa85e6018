#!/usr/bin/env python
"""Which bindings dominate one evaluation of a Drake-built program, and what a step costs.

For each program of ``drake_svgd.problems.drake_programs`` named (default: the pendulum's
``DirectCollocation``, the IK shelf and the acrobot's ``KinematicTrajectoryOptimization``), at n
particles drawn by the program's own sampler: every cost and constraint binding is evaluated
alone with gradients through the adapter (``ProgramAdapter.evaluate_binding``), best of
``--repeats``; rows group the bindings by evaluator type and evaluation path (``generic`` =
per-particle AutoDiff ``Eval``, the others vectorised). Beside them, in the same run: one whole
``evaluate(X, gradients=True)``, the same without gradients, and one whole default Stein step
at those particles (``build_step`` of the default recipe, its own evaluations included), so
each share reads as a fraction of what a step costs.

Usage::

    python bench/bench_binding_profile.py [--programs pendulum_swingup ik_shelf ...]
        [--n 20] [--repeats 5] [--json bench/results/binding_profile.json]
"""
from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict
from typing import Dict, List, Sequence

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from bench.reporting import best_time as _best  # noqa: E402
from bench.reporting import machine, write_json  # noqa: E402
from drake_svgd.problems.drake_programs import build  # noqa: E402
from drake_svgd.program import ProgramAdapter  # noqa: E402

DEFAULT_PROGRAMS = ("pendulum_swingup", "ik_shelf", "acrobot_obstacle")


def _step_seconds(adapter: ProgramAdapter, X: np.ndarray, alpha: float, repeats: int) -> float:
    """One step of the default recipe at ``X`` (its trials' evaluations included)."""
    from drake_svgd.stein.drivers import build_step, init
    from drake_svgd.stein.methods import RECIPES, for_problem
    parts = for_problem(RECIPES["hybrid"], adapter).parts(alpha)
    state, run_, _ = init(adapter, X, parts, alpha)
    step = build_step(run_)
    return _best(lambda: step(state), repeats)


def profile(name: str, n: int, repeats: int, seed: int = 0) -> Dict[str, object]:
    program = build(name)
    adapter = ProgramAdapter(program.prog)
    X = program.draw_starts(n, np.random.default_rng(seed))
    groups: Dict[tuple, Dict[str, float]] = defaultdict(lambda: {"count": 0, "seconds": 0.0})
    for is_cost, bindings in ((True, adapter.cost_bindings), (False,
                                                              adapter.constraint_bindings)):
        kinds = adapter.kernel_kinds
        for i, binding in enumerate(bindings):
            seconds = _best(lambda i=i, c=is_cost: adapter.evaluate_binding(
                i, X, gradients=True, cost=c), repeats)
            label = type(binding.evaluator()).__name__
            path = next((k for nm, k in kinds.items() if nm.startswith(label)), "?")
            key = ("cost" if is_cost else "constraint", label, path)
            groups[key]["count"] += 1
            groups[key]["seconds"] += seconds
    whole = _best(lambda: adapter.evaluate(X, gradients=True), repeats)
    values_only = _best(lambda: adapter.evaluate(X, gradients=False), repeats)
    step = _step_seconds(adapter, X, program.alpha, max(1, repeats // 2))
    rows = [{"role": role, "evaluator": label, "path": path, "count": int(g["count"]),
             "ms": 1e3 * g["seconds"], "share_of_evaluation": g["seconds"] / whole,
             "us_per_particle_binding": 1e6 * g["seconds"] / (n * g["count"])}
            for (role, label, path), g in groups.items()]
    rows.sort(key=lambda r: -r["ms"])
    return {"program": name, "n": n, "num_vars": int(X.shape[1]), "rows": rows,
            "evaluation_ms": 1e3 * whole, "values_only_ms": 1e3 * values_only,
            "step_ms": 1e3 * step, "evaluations_per_step": step / whole}


def markdown(results: Sequence[Dict[str, object]]) -> str:
    lines = ["| program | n | role | evaluator | path | bindings | ms (all n) | µs per "
             "particle-binding | share of one evaluation |",
             "|---|---:|---|---|---|---:|---:|---:|---:|"]
    for r in results:
        for row in r["rows"]:
            lines.append(f"| {r['program']} | {r['n']} | {row['role']} | {row['evaluator']} | "
                         f"{row['path']} | {row['count']} | {row['ms']:.2f} | "
                         f"{row['us_per_particle_binding']:.1f} | "
                         f"{100 * row['share_of_evaluation']:.0f} % |")
    lines += ["", "| program | n | one evaluation with gradients, ms | values only, ms | one "
              "default step, ms | step / evaluation |", "|---|---:|---:|---:|---:|---:|"]
    for r in results:
        lines.append(f"| {r['program']} | {r['n']} | {r['evaluation_ms']:.2f} | "
                     f"{r['values_only_ms']:.2f} | {r['step_ms']:.2f} | "
                     f"{r['evaluations_per_step']:.1f} |")
    return "\n".join(lines)


def main(argv: List[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--programs", nargs="+", default=list(DEFAULT_PROGRAMS))
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    results = [profile(name, args.n, args.repeats) for name in args.programs]
    print(markdown(results))
    if args.json:
        write_json(args.json, {"machine": machine(), "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
