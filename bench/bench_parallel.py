#!/usr/bin/env python
"""Scale-out of per-particle evaluations over an executor: serial vs process pool vs Dask.

Two programs whose bindings all take the per-particle AutoDiff (generic) path:

* ``arm``: the arm IK problem with collision clearance built with
  ``make_arm_ik_problem(vectorized=False)`` (plain Drake per-point functions: FK, SE(3) log,
  SceneGraph signed distances, about 1.5 ms per particle with gradients);
* ``python``: a 2D program with a Python-function cost and constraint (microseconds per
  particle: where transfer overhead shows).

For each, in one interleaved run (serial, pool, dask, serial, ...): one
``ProgramAdapter.evaluate`` with gradients at ``n`` particles, and a whole
``SvgdSolver().Solve`` (Q method) of ``steps`` gradient steps (line-search trials included). The
parallel runs must give exactly the serial particles. ``--workers`` (2 here) is the
number of processes evaluating at once (``max_workers``): this one and ``workers - 1``
executor workers.

Usage::

    python bench/bench_parallel.py [--workers 2] [--arm-n 60] [--steps 4] [--repeats 2]
                                   [--no-dask] [--json bench/results/parallel.json]
"""
from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from reporting import write_json  # noqa: E402

from drake_svgd import SvgdOptions, SvgdSolver  # noqa: E402
from drake_svgd.parallel import ExecutorEvaluation  # noqa: E402
from drake_svgd.problems.arm_ik import make_arm_ik_problem  # noqa: E402
from drake_svgd.program import ProgramAdapter  # noqa: E402
from drake_svgd.solver import sample  # noqa: E402

#: Serial variants of the line-search trials (``ProgramAdapter.gradients_are_free``; plain
#: "serial" is the default: with gradients, the accepted trial's evaluation reused).
TRIAL_VARIANTS = {"serial, trials values only": False, "serial, trials with gradients": True}


def python_function_program():
    """Python-function cost and disk constraint (the generic path), box [-2, 2]^2."""
    from pydrake.solvers import MathematicalProgram
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(lambda z: z[0] + z[1] + 0.1 * (z[0] * z[1]) ** 2, vars=x, description="f")
    prog.AddConstraint(lambda z: np.array([z[0] ** 2 + z[1] ** 2]), [-np.inf], [2.0], vars=x,
                       description="disk")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


ARM_FACTORY = functools.partial(make_arm_ik_problem, vectorized=False)


def _cases(arm_n: int, python_n: int, steps: int):
    arm = ARM_FACTORY()
    return {
        "arm": dict(factory=ARM_FACTORY, prog=arm.prog, n=arm_n,
                    X=arm.random_q(arm_n, seed=0),
                    options=SvgdOptions(num_particles=arm_n, max_steps=steps, seed=0,
                                        alpha=10.0, method="Q")),
        "python": dict(factory=python_function_program, prog=python_function_program(),
                       n=python_n, X=np.random.default_rng(0).uniform(-2, 2, (python_n, 2)),
                       options=SvgdOptions(num_particles=python_n, max_steps=steps, seed=0,
                                           method="Q")),
    }


def run(workers: int = 2, arm_n: int = 60, python_n: int = 2000, steps: int = 4,
        repeats: int = 2, use_dask: bool = True) -> dict:
    cases = _cases(arm_n, python_n, steps)
    executors = {}
    closers = []
    pool = ProcessPoolExecutor(max_workers=workers)
    closers.append(pool.shutdown)
    executors["process pool"] = pool
    if use_dask:
        try:
            import distributed
            cluster = distributed.LocalCluster(processes=True, n_workers=workers,
                                               threads_per_worker=1, dashboard_address=None,
                                               silence_logs=logging.WARNING)
            client = distributed.Client(cluster)
            closers += [cluster.close, client.close]
            executors["dask"] = client.get_executor()
        except ImportError:
            pass
    out = {"workers": workers, "cpu_count": os.cpu_count(), "load_before": os.getloadavg(),
           "cases": {}}
    try:
        for name, c in cases.items():
            serial = ProgramAdapter(c["prog"])
            adapters = {"serial": serial}
            for ex_name, ex in executors.items():
                adapters[ex_name] = ProgramAdapter(
                    c["prog"], parallel=ExecutorEvaluation(ex, c["factory"], workers))
            for a in adapters.values():      # warm up: workers build their programs
                a.evaluate(c["X"])
            eval_times = {k: [] for k in adapters}
            solve_times = {k: [] for k in adapters}
            particles = {}
            for _ in range(repeats):
                for k, a in adapters.items():
                    t = time.perf_counter()
                    a.evaluate(c["X"])
                    eval_times[k].append(time.perf_counter() - t)
                for k in list(adapters) + list(TRIAL_VARIANTS):
                    opts = c["options"]
                    solver = SvgdSolver()
                    if k in executors:
                        solver = SvgdSolver(executor=executors[k],
                                            program_factory=c["factory"], max_workers=workers)
                    t = time.perf_counter()
                    if k in TRIAL_VARIANTS:
                        adapter = ProgramAdapter(c["prog"])
                        adapter.gradients_are_free = TRIAL_VARIANTS[k]
                        r = sample(adapter, None, opts)
                    else:
                        r = solver.Solve(c["prog"], None, opts)
                    solve_times.setdefault(k, []).append(time.perf_counter() - t)
                    particles[k] = r.particles
            same = {k: bool(np.array_equal(particles[k], particles["serial"]))
                    for k in particles}
            ev = {k: float(np.median(v)) for k, v in eval_times.items()}
            so = {k: float(np.median(v)) for k, v in solve_times.items()}
            out["cases"][name] = {
                "n": c["n"], "steps": steps, "evaluate_s": ev, "solve_s": so,
                "evaluate_speedup": {k: ev["serial"] / v for k, v in ev.items()},
                "solve_speedup": {k: so["serial"] / v for k, v in so.items()},
                "same_particles_as_serial": same,
            }
    finally:
        for close in reversed(closers):
            try:
                close()
            except Exception:  # noqa: BLE001  best-effort shutdown of the benchmark's pools
                pass
    out["load_after"] = os.getloadavg()
    return out


def table(out: dict) -> str:
    lines = [f"Scale-out over {out['workers']} processes (this one and {out['workers'] - 1} "
             f"executor worker(s); {out['cpu_count']} CPUs, 1-min load "
             f"{out['load_before'][0]:.1f} before, {out['load_after'][0]:.1f} after)", "",
             "| program | n | executor | evaluate ms | speed-up | solve s | speed-up "
             "| same particles |", "|---|---:|---|---:|---:|---:|---:|---|"]
    for name, c in out["cases"].items():
        for k in c["solve_s"]:
            ev = (f"{1e3 * c['evaluate_s'][k]:.1f} | {c['evaluate_speedup'][k]:.2f}x"
                  if k in c["evaluate_s"] else "– | –")
            lines.append(f"| {name} | {c['n']} | {k} | {ev} | {c['solve_s'][k]:.2f} "
                         f"| {c['solve_speedup'][k]:.2f}x | "
                         f"{c['same_particles_as_serial'][k]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--arm-n", type=int, default=60)
    ap.add_argument("--python-n", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--json", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                   "results", "parallel.json"))
    args = ap.parse_args(argv)
    out = run(args.workers, args.arm_n, args.python_n, args.steps, args.repeats,
              not args.no_dask)
    print(table(out))
    if args.json:
        write_json(args.json, out)
    ok = all(all(c["same_particles_as_serial"].values()) for c in out["cases"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
