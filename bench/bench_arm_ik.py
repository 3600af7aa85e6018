#!/usr/bin/env python
"""Benchmark the arm IK experiment: steps and wall time to an all-feasible particle set, the
paper's plain Q method against our design, and where one gradient step's time goes.

Interleaved in one run (paper, ours, paper, ours, ...) so machine-load drift hits both:
each run is ``run_cell`` of ``drake_svgd.experiments.arm_ik`` (Q method, augmented
Lagrangian) from its own initial draw; reported are the steps and seconds until every
particle is feasible to 1e-6 (or "not feasible" within ``--max-steps``) and the ratio of
the medians.

Per-step split, at the final particles of the last "ours" run: the problem evaluation's
parts -- forward kinematics with the EE Jacobian (``_kin``, the double plant), the SE(3)-log
cost and placement residuals on top of it, the SceneGraph clearance query -- and the Stein
kernel (``RBFKernel()(X)`` + ``stein_direction``). One gradient step evaluates the problem
once with gradients and, in the line search, a few more times without.

Usage::

    python bench/bench_arm_ik.py [--n 50] [--max-steps 600] [--repeats 1]
                                 [--json bench/results/arm_ik.json]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _time(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> int:
    from drake_svgd.experiments.arm_ik import DEFAULT_ALPHA, DESIGNS, run_cell
    from drake_svgd.problems.arm_ik import make_arm_ik_problem
    from drake_svgd.stein.kernels import RBFKernel, stein_direction

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--max-steps", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--alpha", type=float, default=DEFAULT_ALPHA)
    ap.add_argument("--json", default="bench/results/arm_ik.json")
    args = ap.parse_args(argv)

    arm = make_arm_ik_problem()
    runs = {"paper": [], "ours": []}
    last_ours = None
    for rep in range(args.repeats):
        for design in ("paper", "ours"):
            fraction, overrides = DESIGNS[design]["Q"]
            row, Q = run_cell(arm, design, "Q", "augmented_lagrangian", args.n, fraction,
                              overrides, args.alpha, args.max_steps, seed=rep)
            runs[design].append(row)
            if design == "ours":
                last_ours = Q
            print(f"  {design:5s} seed {rep}: feasible after {row.steps_to_feasible} steps, "
                  f"{row.time_to_feasible} s; run {row.gradient_steps} steps "
                  f"{row.wall_time:.1f} s", flush=True)

    X = np.array(last_ours)
    kin = arm._kin

    def fresh(fn):
        def call():
            kin._last_Q = None  # defeat the one-entry cache: time the work itself
            fn(X)
        return call

    t_fk = _time(fresh(kin))
    t_cost_fk = _time(fresh(lambda Z: (arm.cost_batch(Z), arm.tilt_batch(Z),
                                       arm.height_batch(Z))))
    kin(X)
    t_clear = _time(lambda: arm.clearance_batch(X))  # FK cached: the collision part alone
    G = np.random.default_rng(0).standard_normal(X.shape)
    t_kernel = _time(lambda: stein_direction(RBFKernel()(X), G))
    split = {"fk_ms": 1e3 * t_fk, "cost_and_residuals_ms": 1e3 * (t_cost_fk - t_fk),
             "collision_ms": 1e3 * t_clear, "kernel_ms": 1e3 * t_kernel}
    total = sum(split.values())

    def med(design, attr):
        vals = [getattr(r, attr) for r in runs[design]]
        return None if any(v is None for v in vals) else float(np.median(vals))

    print(f"\nArm IK, Q method with augmented Lagrangian, n = {args.n}, alpha = {args.alpha:g}, "
          f"budget {args.max_steps} steps, {args.repeats} interleaved repeat(s), "
          f"load average {os.getloadavg()[0]:.1f}\n")
    print("| design | steps to all feasible @1e-6 | time to feasible [s] | run steps "
          "| run time [s] | ms per step |")
    print("|---|---|---|---|---|---|")
    for design in ("paper", "ours"):
        s, t = med(design, "steps_to_feasible"), med(design, "time_to_feasible")
        steps, wall = med(design, "gradient_steps"), med(design, "wall_time")
        print(f"| {design} | {'not feasible' if s is None else int(s)} | "
              f"{'-' if t is None else f'{t:.1f}'} | {int(steps)} | {wall:.1f} | "
              f"{1e3 * wall / steps:.1f} |")
    tp, to = med("paper", "time_to_feasible"), med("ours", "time_to_feasible")
    if tp is not None and to is not None:
        print(f"\nspeed-up to feasibility (paper / ours, same run): {tp / to:.1f}x")
    print(f"\nOne evaluation at n = {args.n} (median of 5), the parts of a gradient step:\n")
    print("| part | ms | share |")
    print("|---|---|---|")
    for k, v in split.items():
        print(f"| {k[:-3]} | {v:.2f} | {v / total:.0%} |")
    result = {"n": args.n, "alpha": args.alpha, "max_steps": args.max_steps,
              "load_average": os.getloadavg()[0],
              "runs": {d: [vars(r) for r in rs] for d, rs in runs.items()}, "split_ms": split}
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"\njson: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
