#!/usr/bin/env python
"""Benchmark the arm IK experiment: steps and wall time until every particle is feasible,
where one step's time goes, the clearance queries side by side, and SNOPT in the same run.

Per design (``DESIGNS`` of ``drake_svgd.experiments.arm_ik``, Q method with augmented
Lagrangian, ``run_cell`` from its own initial draw): steps and seconds until every particle
is feasible to 1e-6, the whole run, and the split of the run's time into

* ``kinematics+clearance``: the one per-particle Drake loop (``CalcRobotClearance`` plus the
  EE pose and Jacobian), timed around every call, with the rows it computed (one per
  particle per evaluation: the accepted trial's evaluation serves the next step, so an
  accepted point is not computed again);
* ``stein kernel``: the kernel and Stein direction, timed on the final particles x steps;
* ``rest``: the vectorised SE(3) log / residual numpy, the adapter and the driver.

Then, at the final particles, one evaluation of each clearance path: the per-pair Python
loop (``clearance_query="pairs"``), one ``ComputeSignedDistancePairwiseClosestPoints`` per
particle with arm-arm pairs filtered (prototype, here only), ``CalcRobotClearance``
(``"checker"``, used) and the plant FK + Jacobian loop alone. Last, ``--snopt`` SNOPT solves
from the same initial particles: the time ratio SVGD-to-feasible / SNOPT is robust to load.

Usage::

    python bench/bench_arm_ik.py [--n 50] [--max-steps 1000] [--designs ours paper]
                                 [--snopt 50] [--json bench/results/arm_ik.json]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _median_time(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _pairwise_prototype(problem, Q, influence):
    """Per particle one ComputeSignedDistancePairwiseClosestPoints on a scene whose arm-arm
    pairs are filtered; per link the smallest distance (values only, as a lower bound on the
    cost of this path: a gradient would need the witness points too)."""
    from pydrake.systems.framework import DiagramBuilder

    from drake_svgd.problems.arm_ik import ARM_LINKS, build_arm_scene
    builder = DiagramBuilder()
    plant, _ = build_arm_scene(builder, problem.table_height, arm_self_collisions=False)
    diagram = builder.Build()
    ctx = plant.GetMyContextFromRoot(diagram.CreateDefaultContext())
    port = plant.get_geometry_query_input_port()
    link_of = {g: li for li, nm in enumerate(ARM_LINKS)
               for g in plant.GetCollisionGeometriesForBody(plant.GetBodyByName(nm))}

    def run():
        d = np.full((Q.shape[0], len(ARM_LINKS)), influence)
        for i, q in enumerate(Q):
            plant.SetPositions(ctx, q)
            for r in port.Eval(ctx).ComputeSignedDistancePairwiseClosestPoints(influence):
                li = link_of.get(r.id_A, link_of.get(r.id_B))
                d[i, li] = min(d[i, li], r.distance)
        return d

    return run


def main(argv=None) -> int:
    from drake_svgd.experiments.arm_ik import (
        DEFAULT_ALPHA,
        DESIGNS,
        initial_particles,
        run_cell,
        run_snopt,
    )
    from drake_svgd.problems.arm_ik import make_arm_ik_problem
    from drake_svgd.stein.kernels import stein_direction

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--max-steps", type=int, default=1000)
    ap.add_argument("--designs", nargs="+", default=["ours"], choices=tuple(DESIGNS))
    ap.add_argument("--alpha", type=float, default=DEFAULT_ALPHA)
    ap.add_argument("--snopt", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="bench/results/arm_ik.json")
    args = ap.parse_args(argv)

    arm = make_arm_ik_problem()
    kin = arm._kin
    inner = kin._checker
    counter = {"time": 0.0, "rows": 0}

    def timed(Z):
        t0 = time.perf_counter()
        out = inner(Z)
        counter["time"] += time.perf_counter() - t0
        counter["rows"] += Z.shape[0]
        return out

    kin._checker = timed
    load_start = os.getloadavg()[0]
    runs, finals = {}, {}
    for design in args.designs:
        counter.update(time=0.0, rows=0)
        fraction, recipe = DESIGNS[design]["Q"]
        row, Q = run_cell(arm, design, "Q", "augmented_lagrangian", args.n, fraction,
                          recipe, args.alpha, args.max_steps, seed=args.seed)
        kernel = recipe.parts(args.alpha).kernel
        G = np.random.default_rng(0).standard_normal(Q.shape)
        step = lambda kernel=kernel, Q=Q, G=G: stein_direction(kernel(Q), G)  # noqa: E731
        t_kernel = _median_time(step) * row.gradient_steps
        runs[design] = {"row": vars(row), "kinematics_clearance_s": counter["time"],
                        "rows_computed": counter["rows"],
                        "rows_per_particle_step": counter["rows"] / (args.n * row.gradient_steps),
                        "stein_kernel_s": t_kernel,
                        "rest_s": row.wall_time - counter["time"] - t_kernel}
        finals[design] = Q
        print(f"  {design}: feasible after {row.steps_to_feasible} steps, "
              f"{row.time_to_feasible} s; run {row.gradient_steps} steps {row.wall_time:.1f} s",
              flush=True)
    kin._checker = inner

    snopt = None
    if args.snopt:
        fraction = DESIGNS[args.designs[0]]["Q"][0]
        snopt = run_snopt(arm, initial_particles(arm, args.snopt, args.seed, fraction))
    load_end = os.getloadavg()[0]

    # One evaluation of each clearance path at the final particles of the first design.
    Q = finals[args.designs[0]]
    pairs = make_arm_ik_problem(clearance_query="pairs")
    plant, ctx = arm.plant, arm.plant_context
    ee, world = plant.GetFrameByName("iiwa_link_ee"), plant.world_frame()
    from pydrake.multibody.tree import JacobianWrtVariable

    def fk_only():
        for q in Q:
            plant.SetPositions(ctx, q)
            ee.CalcPoseInWorld(ctx).GetAsMatrix34()
            plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, ee, np.zeros(3),
                                              world, world)

    def checker_only():
        for q in Q:
            arm.checker.CalcRobotClearance(q, arm.clearance_influence)

    paths = {"plant FK + EE Jacobian only": fk_only,
             "CalcRobotClearance only": checker_only,
             "checker path (used): both, one loop": lambda: inner(Q),
             "pairwise query per particle (prototype, values only)":
                 _pairwise_prototype(arm, Q, arm.clearance_influence),
             "per-pair Python loop (clearance_query='pairs')": lambda: pairs._kin._pairs(Q)}
    path_ms = {k: 1e3 * _median_time(f) for k, f in paths.items()}

    print(f"\nArm IK, Q method with augmented Lagrangian, n = {args.n}, alpha = {args.alpha:g}, "
          f"budget {args.max_steps} steps, load average {load_start:.1f} -> {load_end:.1f}\n")
    print("| design | steps to all feasible @1e-6 | time to feasible [s] | run steps "
          "| run time [s] | ms per step | rows computed per particle-step |")
    print("|---|---|---|---|---|---|---|")
    for design, r in runs.items():
        row = r["row"]
        s, t = row["steps_to_feasible"], row["time_to_feasible"]
        print(f"| {design} | {'not feasible' if s is None else s} | "
              f"{'-' if t is None else f'{t:.1f}'} | {row['gradient_steps']} | "
              f"{row['wall_time']:.1f} | {1e3 * row['wall_time'] / row['gradient_steps']:.1f} | "
              f"{r['rows_per_particle_step']:.2f} |")
    print("\nWhere a run's time goes:\n\n| design | kinematics + clearance (Drake loop) "
          "| Stein kernel | rest (numpy SE(3), adapter, driver) |\n|---|---|---|---|")
    for design, r in runs.items():
        wall = r["row"]["wall_time"]
        print(f"| {design} | {r['kinematics_clearance_s']:.1f} s "
              f"({r['kinematics_clearance_s'] / wall:.0%}) | {r['stein_kernel_s']:.2f} s "
              f"({r['stein_kernel_s'] / wall:.0%}) | {r['rest_s']:.1f} s "
              f"({r['rest_s'] / wall:.0%}) |")
    print(f"\nOne evaluation of {Q.shape[0]} final particles (median of 5):\n\n| path | ms "
          "| us per particle |\n|---|---|---|")
    for k, v in path_ms.items():
        print(f"| {k} | {v:.2f} | {1e3 * v / Q.shape[0]:.0f} |")
    if snopt is not None:
        first = runs[args.designs[0]]["row"]
        t_svgd = first["time_to_feasible"]
        ratio = "-" if t_svgd is None else f"{t_svgd / snopt.wall_time:.2f}"
        print(f"\nSNOPT: {snopt.num_solves} solves in {snopt.wall_time:.1f} s, "
              f"{snopt.num_checked} feasible, {snopt.num_distinct} distinct. SVGD "
              f"({args.designs[0]}) to all feasible / {snopt.num_solves} SNOPT solves: "
              f"{ratio}")
    result = {"n": args.n, "alpha": args.alpha, "max_steps": args.max_steps,
              "load_average": [load_start, load_end], "runs": runs,
              "clearance_paths_ms": path_ms,
              "snopt": None if snopt is None else snopt.to_json()}
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"\njson: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
