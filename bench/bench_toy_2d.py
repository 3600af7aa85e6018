"""The paper's 2D example (``drake-svgd toy2d``): where its wall time goes.

Two tables. (1) The whole job: each cell's gradient steps, solve and EMD seconds, ms per
step and CPU seconds, and the pool's schedule (which worker ran which cell when, and how
long a worker waited for the other at the end). (2) One step of a p cell and of the
default at the same particles, split into the kernel call (the median-heuristic bandwidth),
the Stein direction (the fused pass over the kernel's tiles), the program's evaluations
(the line search's trials and the accepted point's gradients) and the rest of the step
(formulation, box, stopping test, the driver's bookkeeping).

    python bench/bench_toy_2d.py [--n 300] [--steps 1000] [--split-n 2000] [--json out.json]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.reporting import write_json  # noqa: E402
from drake_svgd.experiments.toy_2d import cell_options, format_schedule, run_toy_2d  # noqa: E402


class _Timed:
    """Calls ``inner`` and adds its seconds to ``totals[key]`` (a part of the step)."""

    def __init__(self, inner, totals, key):
        self.inner, self.totals, self.key = inner, totals, key

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        out = self.inner(*args, **kwargs)
        self.totals[self.key] += time.perf_counter() - start
        return out

    def __getattr__(self, name):
        return getattr(self.inner, name)


class _TimedProblem:
    """The program's adapter with its ``evaluate`` timed; every other attribute passes."""

    def __init__(self, inner, totals):
        self._inner, self._totals = inner, totals

    def evaluate(self, X, gradients=True):
        start = time.perf_counter()
        out = self._inner.evaluate(X, gradients)
        self._totals["evaluations"] += time.perf_counter() - start
        return out

    def __getattr__(self, name):
        return getattr(self._inner, name)


def step_split(method: str, formulation: str, n: int, warm_steps: int, steps: int) -> dict:
    """Seconds per step of each part, over ``steps`` steps after ``warm_steps``."""
    from threadpoolctl import threadpool_limits

    from drake_svgd.problems.toy_2d import make_toy_2d_problem
    from drake_svgd.program import ProgramAdapter
    from drake_svgd.stein.drivers import build_step, init
    from drake_svgd.stein.initial import initial_particles
    from drake_svgd.stein.methods import for_problem

    options = cell_options(method, formulation, n, 1.0, 0, warm_steps + steps)
    totals = dict.fromkeys(("kernel call", "direction", "evaluations"), 0.0)
    problem = _TimedProblem(ProgramAdapter(make_toy_2d_problem(1.0).prog), totals)
    recipe = for_problem(options.recipe, problem)
    parts = recipe.parts(1.0)
    parts = parts._replace(kernel=_Timed(parts.kernel, totals, "kernel call"),
                           direction=_Timed(parts.direction, totals, "direction"))
    rng = np.random.default_rng(0)
    X0 = initial_particles(np.asarray(problem.lower, float), np.asarray(problem.upper, float),
                           None, n, rng, 1.0, None)
    with threadpool_limits(limits=1, user_api="blas"):
        state, run_, _ = init(problem, X0, parts, 1.0)
        step = build_step(run_)
        for _ in range(warm_steps):
            state, _, _ = step(state)
        for key in totals:
            totals[key] = 0.0
        start = time.perf_counter()
        for _ in range(steps):
            state, _, _ = step(state)
        total = time.perf_counter() - start
    split = {key: 1000.0 * value / steps for key, value in totals.items()}
    split["rest"] = 1000.0 * total / steps - sum(split.values())
    split["step"] = 1000.0 * total / steps
    return split


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300, help="particles of the whole job")
    parser.add_argument("--steps", type=int, default=None,
                        help="step budget per cell (default: 1000 at n < 2000, else 2000)")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--split-n", type=int, default=2000, help="particles of the split")
    parser.add_argument("--split-steps", type=int, default=30)
    parser.add_argument("--skip-job", action="store_true", help="only the step split")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    out = {"load": os.getloadavg()}
    print(f"load {out['load'][0]:.2f}")
    if not args.skip_job:
        steps = args.steps or (2000 if args.n >= 2000 else 1000)
        report = run_toy_2d(num_particles=args.n, max_steps=steps, out_dir=None,
                            make_figure=False, log=None, workers=args.workers)
        print(f"\ntoy2d, {args.n} particles, <= {steps} steps per cell: "
              f"{report.wall_time:.1f} s wall")
        print("| cell | steps | solve [s] | ms / step | EMD [s] | CPU [s] | EMD / floor |")
        print("|---|---|---|---|---|---|---|")
        for r in report.rows:
            print(f"| {r.method}/{r.formulation} | {r.gradient_steps} | {r.wall_time:.1f} | "
                  f"{1000 * r.wall_time / max(r.gradient_steps, 1):.1f} | "
                  f"{r.emd_time:.1f} | {r.cpu_time:.1f} | "
                  f"{r.emd_over_floor:.2f} |")
        print("  " + format_schedule(report.schedule))
        out["job"] = report.to_json()
    out["split"] = {}
    print(f"\none step at n = {args.split_n}, d = 2 (ms; after 200 steps, mean of "
          f"{args.split_steps})")
    print("| cell | step | kernel call (bandwidth) | direction (fused pass) | evaluations "
          "| rest |")
    print("|---|---|---|---|---|---|")
    for method, formulation in (("p", "augmented_lagrangian"),
                                ("hybrid", "augmented_lagrangian")):
        s = step_split(method, formulation, args.split_n, 200, args.split_steps)
        out["split"][f"{method}/{formulation}"] = s
        print(f"| {method}/{formulation} | {s['step']:.1f} | {s['kernel call']:.1f} | "
              f"{s['direction']:.1f} ({100 * s['direction'] / s['step']:.0f} %) | "
              f"{s['evaluations']:.1f} | {s['rest']:.1f} |")
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    main()
