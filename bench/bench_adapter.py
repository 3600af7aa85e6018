#!/usr/bin/env python
"""Benchmark the Drake adapter's batched evaluation against Drake's per-particle evaluation.

For each binding type, one program holding just that binding is evaluated (values and
gradients) at ``n`` particles by ``ProgramAdapter.evaluate`` and by a per-particle
``prog.EvalBinding(binding, InitializeAutoDiff(x))`` loop, in the same run. For the generic
(per-particle AutoDiff) path the reference is also a bare loop over
``binding.evaluator().Eval(InitializeAutoDiff(z))``, with and without the
``ExtractValue``/``ExtractGradient`` needed to get numbers out.

Usage::

    python bench/bench_adapter.py [--n 2000] [--json bench/results/adapter.json]

Targets: fast paths >= 50x faster than EvalBinding; generic within 1.2x of the bare loop.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Callable, Dict, List

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import pydrake  # noqa: E402
import pydrake.symbolic as sym  # noqa: E402
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff  # noqa: E402
from pydrake.solvers import (  # noqa: E402
    L1NormCost,
    LInfNormCost,
    MathematicalProgram,
    PerspectiveQuadraticCost,
)

from bench.reporting import best_time as _best  # noqa: E402
from drake_svgd.evaluators import AddVectorizedConstraint, AddVectorizedCost  # noqa: E402
from drake_svgd.program import ProgramAdapter  # noqa: E402

D = 6  # decision variables per benchmark program


def _best_interleaved(fns: List[Callable[[], object]], repeats: int) -> List[float]:
    """Best time of each function, running them alternately so load drift hits all alike."""
    best = [np.inf] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def _new():
    prog = MathematicalProgram()
    return prog, prog.NewContinuousVariables(D, "x")


def _ring_batch(Z):
    vals = np.stack([Z[:, 0] ** 2 + Z[:, 1] ** 2, Z[:, 0] * Z[:, 1]], axis=1)
    J = np.empty((Z.shape[0], 2, 2))
    J[:, 0, 0], J[:, 0, 1] = 2 * Z[:, 0], 2 * Z[:, 1]
    J[:, 1, 0], J[:, 1, 1] = Z[:, 1], Z[:, 0]
    return vals, J


def _quartic_batch(Z):
    return (Z ** 4).sum(axis=1), 4 * Z ** 3


def _ik_program():
    """A 3-link planar arm; one IK PositionConstraint (a C++ evaluator on the generic path)."""
    from pydrake.math import RigidTransform
    from pydrake.multibody.inverse_kinematics import InverseKinematics
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.multibody.tree import FixedOffsetFrame, RevoluteJoint, SpatialInertia, UnitInertia

    plant = MultibodyPlant(0.0)
    parent_frame = plant.world_frame()
    for i in range(3):
        body = plant.AddRigidBody(f"link{i}", SpatialInertia(
            1.0, np.zeros(3), UnitInertia.SolidBox(0.1, 0.1, 1.0)))
        plant.AddJoint(RevoluteJoint(f"j{i}", parent_frame, body.body_frame(),
                                     [0.0, 1.0, 0.0]))
        parent_frame = plant.AddFrame(FixedOffsetFrame(
            f"tip{i}", body.body_frame(), RigidTransform([0.0, 0.0, 1.0])))
    plant.Finalize()
    ik = InverseKinematics(plant, with_joint_limits=False)
    ik.AddPositionConstraint(plant.GetFrameByName("tip2"), [0.0, 0.0, 0.0],
                             plant.world_frame(), [-0.5, -0.1, -0.5], [0.5, 0.1, 0.5])
    return ik.prog()


def cases() -> Dict[str, Callable[[], MathematicalProgram]]:
    """name -> builder of a program with exactly one (benchmarked) binding."""
    rng = np.random.default_rng(0)
    A3 = rng.normal(size=(3, 4))

    def one(add):
        def build():
            prog, x = _new()
            add(prog, x)
            return prog
        return build

    return {
        "LinearCost": one(lambda p, x: p.AddLinearCost(rng.normal(size=4), 1.0, x[[4, 0, 2, 1]])),
        "QuadraticCost": one(lambda p, x: p.AddQuadraticCost(np.eye(4) * 2, np.ones(4), 0.5,
                                                             x[[5, 1, 2, 3]])),
        "L2NormCost": one(lambda p, x: p.AddL2NormCost(A3, np.ones(3), x[[0, 1, 2, 3]])),
        "L1NormCost": one(lambda p, x: p.AddCost(L1NormCost(A3, np.ones(3)), x[[0, 1, 2, 3]])),
        "LInfNormCost": one(lambda p, x: p.AddCost(LInfNormCost(A3, np.ones(3)),
                                                   x[[0, 1, 2, 3]])),
        "PerspectiveQuadraticCost": one(lambda p, x: p.AddCost(PerspectiveQuadraticCost(
            np.vstack([np.zeros(4), A3]), np.array([5.0, 0, 0, 0])), x[[0, 1, 2, 3]])),
        "ExpressionCost (sin/exp)": one(lambda p, x: p.AddCost(
            sym.sin(x[0]) * sym.exp(x[1]) + x[2] ** 2 * sym.cos(x[3]))),
        "LinearConstraint (3 rows)": one(lambda p, x: p.AddLinearConstraint(
            A3, -np.ones(3), np.ones(3), x[[0, 1, 2, 3]])),
        "LinearEqualityConstraint": one(lambda p, x: p.AddLinearEqualityConstraint(
            A3, np.ones(3), x[[0, 1, 2, 3]])),
        "QuadraticConstraint (x0²+x1²<=2)": one(lambda p, x: p.AddConstraint(
            x[0] ** 2 + x[1] ** 2 <= 2)),
        "LorentzConeConstraint": one(lambda p, x: p.AddLorentzConeConstraint(
            np.vstack([np.zeros(4), A3]), np.array([3.0, 0, 0, 0]), x[[0, 1, 2, 3]])),
        "RotatedLorentzConeConstraint": one(lambda p, x: p.AddRotatedLorentzConeConstraint(
            np.vstack([np.zeros((2, 4)), A3]), np.array([2.0, 2.0, 0, 0, 0]),
            x[[0, 1, 2, 3]])),
        "ExpressionConstraint (sin)": one(lambda p, x: p.AddConstraint(
            sym.sin(x[3]) * x[0] + sym.exp(x[1]) <= 0.5)),
        "Vectorized cost (batch_func)": one(lambda p, x: AddVectorizedCost(
            p, _quartic_batch, x[[0, 1, 2]])),
        "Vectorized constraint (batch_func)": one(lambda p, x: AddVectorizedConstraint(
            p, _ring_batch, [-np.inf, -0.5], [1.0, 0.5], x[[3, 1]])),
        "generic: PyFunctionCost": one(lambda p, x: p.AddCost(
            lambda z: z[0] * z[1] + z[2] * z[2], x[[0, 1, 2]])),
        "generic: PyFunctionConstraint": one(lambda p, x: p.AddConstraint(
            lambda z: np.array([z[0] * z[1], z[2] - z[0]]), [-1.0, 0.0], [1.0, 0.0],
            x[[0, 1, 2]])),
        "generic: IK PositionConstraint": _ik_program,
    }


def bench_one(name: str, prog: MathematicalProgram, n: int, ref_n: int, repeats: int) -> dict:
    # One binding on some of the variables: evaluation only, the target need not be proper.
    adapter = ProgramAdapter(prog, require_proper_target=False)
    bindings = adapter.cost_bindings + adapter.constraint_bindings
    assert len(bindings) == 1, f"{name}: expected one non-box binding, got {len(bindings)}"
    binding = bindings[0]
    kind = next(iter(adapter.kernel_kinds.values()))
    d = adapter.num_vars
    X = np.random.default_rng(1).uniform(-0.8, 0.8, (n, d))
    adapter.evaluate(X[:8])  # warm-up (first-use shape checks, caches)
    t_adapter = _best(lambda: adapter.evaluate(X), repeats) / n

    Xr = X[:ref_n]

    def evalbinding_loop():
        for x in Xr:
            prog.EvalBinding(binding, InitializeAutoDiff(x))

    t_evalbinding = _best(evalbinding_loop, repeats) / len(Xr)
    row = dict(type=name, path=kind, n=n, adapter_us=t_adapter * 1e6,
               evalbinding_us=t_evalbinding * 1e6, speedup=t_evalbinding / t_adapter)
    if kind == "generic":
        ev = binding.evaluator()
        idx = np.asarray(prog.FindDecisionVariableIndices(binding.variables()))
        Z = X[:, idx]
        E = ev.Eval

        def bare_eval():
            for z in Z:
                E(InitializeAutoDiff(z))

        def bare_eval_extract():
            for z in Z:
                y = E(InitializeAutoDiff(z))
                ExtractValue(y)
                ExtractGradient(y)

        t_a, t_b, t_c = _best_interleaved(
            [lambda: adapter.evaluate(X), bare_eval, bare_eval_extract], repeats)
        row["adapter_us"] = t_a / n * 1e6
        row["speedup"] = row["evalbinding_us"] / row["adapter_us"]
        row["bare_eval_us"] = t_b / n * 1e6
        row["bare_eval_extract_us"] = t_c / n * 1e6
        row["ratio_vs_bare_eval"] = row["adapter_us"] / row["bare_eval_us"]
        row["ratio_vs_bare_eval_extract"] = row["adapter_us"] / row["bare_eval_extract_us"]
    return row


def main(argv: List[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="particles (default 2000)")
    ap.add_argument("--ref-n", type=int, default=500,
                    help="particles for the EvalBinding reference loop (per-particle cost is "
                         "what is compared; default 500)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                   "results", "adapter.json"))
    args = ap.parse_args(argv)
    if args.n < 1 or args.ref_n < 1 or args.repeats < 1:
        ap.error("--n, --ref-n and --repeats must be >= 1")
    ref_n = min(args.ref_n, args.n)

    rows = []
    for name, build in cases().items():
        rows.append(bench_one(name, build(), args.n, ref_n, args.repeats))

    print(f"\nn = {args.n} particles, values + gradients (µs per particle; best of "
          f"{args.repeats})\n")
    print("| type | path | adapter µs/particle | EvalBinding µs/particle | speed-up |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['type']} | {r['path']} | {r['adapter_us']:.3f} | "
              f"{r['evalbinding_us']:.2f} | {r['speedup']:.0f}x |")
    gen = [r for r in rows if r["path"] == "generic"]
    if gen:
        print("\nGeneric path vs a bare `evaluator().Eval(InitializeAutoDiff(z))` loop\n")
        print("| type | adapter µs | bare Eval µs | ratio | bare Eval+Extract µs | ratio |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in gen:
            print(f"| {r['type']} | {r['adapter_us']:.2f} | {r['bare_eval_us']:.2f} | "
                  f"{r['ratio_vs_bare_eval']:.2f} | {r['bare_eval_extract_us']:.2f} | "
                  f"{r['ratio_vs_bare_eval_extract']:.2f} |")
    fast = [r for r in rows if r["path"] != "generic"]
    ok_fast = all(r["speedup"] >= 50 for r in fast)
    ok_gen = all(r["ratio_vs_bare_eval"] <= 1.2 for r in gen)
    print(f"\nfast paths >= 50x EvalBinding: {'yes' if ok_fast else 'NO'}; "
          f"generic <= 1.2x bare Eval: {'yes' if ok_gen else 'NO'}")

    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(dict(n=args.n, ref_n=ref_n, repeats=args.repeats,
                       drake_version=getattr(pydrake, "__version__", "unknown"),
                       python=platform.python_version(), machine=platform.machine(),
                       targets_met=dict(fast_paths_50x=ok_fast, generic_1p2x=ok_gen),
                       results=rows), f, indent=2)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
