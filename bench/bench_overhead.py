#!/usr/bin/env python
"""Fixed costs of one RBF Stein step at small and moderate n: where the time goes.

One step is ``stein_direction(RBFKernel()(X), G)``. It is split into

* ``bandwidth``: ``median_heuristic_from_particles(X)`` (the exact median of all pairs up
  to ``MEDIAN_MAX_PAIRS`` pairs, a fixed shifted subset above);
* ``kernel call``: ``RBFKernel(bandwidth=h)(X)`` with h fixed (centring, the evaluation
  object; the n^2 work is deferred to the direction);
* ``tile pass``: ``kernels._fused_rbf_pass`` on prepared inputs (exp of each pair once and
  the two products per tile: the n^2 part);
* ``assembly``: the direction minus the tile pass (building [G, X, 1], forming phi);

``kernel + direction`` is the call plus the direction at fixed h, i.e. the step without the
bandwidth. Every stage is timed interleaved with the others (A B C A B C ...), each sample
a loop of enough calls to last about a millisecond; reported is the median time per call.

Correctness: the step's bandwidth, kernel matrix and phi are compared with a straightforward
reference (differences of all pairs, ``np.median`` over the same pairs, exp, the repulsion
summed from its definition, row by row so n = 2000 needs no (n, n, d) tensor); they must
agree to 1e-12 relative.

The second table is the solver's own split of a step on Drake programs of
``problems.drake_programs`` (the default recipe's SVGD phase): the program's evaluations
(values, gradients, line-search trials) against everything else a step does (kernel,
bandwidth, metric, line-search bookkeeping); the circle equality (vectorised, cheap) at every
size, the IK program (Drake's AutoDiff per particle) at the sizes up to 50.

Usage::

    python bench/bench_overhead.py [--sizes 20 50 300 2000] [--dims 2 7] [--repeats 9]
                                   [--json bench/results/overhead.json]
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from typing import Callable, Dict, List

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from reporting import write_json  # noqa: E402

from drake_svgd.stein.kernels import (  # noqa: E402
    MEDIAN_MAX_PAIRS,
    RBFKernel,
    _fused_rbf_pass,
    median_heuristic_from_particles,
    stein_direction,
)

REFERENCE_TOL = 1e-12     # bandwidth, K and phi vs the reference, relative
SAMPLE_SECONDS = 1e-3     # each timing sample loops for about this long


def reference_pairs(X: np.ndarray, max_pairs: int = MEDIAN_MAX_PAIRS) -> np.ndarray:
    """Squared distances of the pairs the median is taken over, from their definition.

    All i < j while there are at most ``max_pairs``; above, the pairs (i, i + s mod n) for
    ``max_pairs // n`` evenly spaced shifts s in 1..n//2 (the documented subset).
    """
    n = X.shape[0]
    if n * (n - 1) // 2 <= max_pairs:
        i, j = np.triu_indices(n, k=1)
        return np.sum((X[i] - X[j]) ** 2, axis=1)
    shifts = np.unique(np.linspace(1, n // 2, max(1, max_pairs // n)).astype(int))
    return np.concatenate([np.sum((X - np.roll(X, -s, axis=0)) ** 2, axis=1)
                           for s in shifts])


def reference_step(X: np.ndarray, G: np.ndarray, rows: int = 128):
    """(h, K, phi) of the median-heuristic RBF step, straight from the definitions."""
    n = X.shape[0]
    h = float(np.median(reference_pairs(X)) / np.log(n + 1.0)) if n > 1 else 1.0
    K = np.empty((n, n))
    phi = np.empty_like(X)
    for i0 in range(0, n, rows):
        diff = X[i0:i0 + rows, None, :] - X[None, :, :]          # x_i - x_j
        Ki = np.exp(-np.sum(diff ** 2, axis=2) / h)
        K[i0:i0 + rows] = Ki
        phi[i0:i0 + rows] = (Ki @ G + np.sum((2.0 / h) * diff * Ki[:, :, None], axis=1)) / n
    return h, K, phi


def _rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)) / max(np.max(np.abs(b)), 1e-300))


def _per_call(fns: List[Callable[[], object]], repeats: int) -> List[float]:
    """Median seconds per call of each function; samples interleaved across functions."""
    numbers = []
    for fn in fns:
        fn()
        t = time.perf_counter()
        fn()
        numbers.append(max(1, int(SAMPLE_SECONDS / max(time.perf_counter() - t, 1e-7))))
    samples: List[List[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, (fn, number) in enumerate(zip(fns, numbers)):
            t = time.perf_counter()
            for _ in range(number):
                fn()
            samples[k].append((time.perf_counter() - t) / number)
    return [float(np.median(s)) for s in samples]


def _problem(n: int, d: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, d)) * np.linspace(0.5, 2.0, d) + 0.3
    return X, -(X - np.linspace(-1.0, 1.0, d)) / np.linspace(0.5, 2.0, d) ** 2


def run_case(n: int, d: int, repeats: int) -> Dict[str, object]:
    X, G = _problem(n, d)
    kernel = RBFKernel()
    ev = kernel(X)
    h = ev.bandwidth
    phi = stein_direction(ev, G)
    h_ref, K_ref, phi_ref = reference_step(X, G)
    errors = {"bandwidth": abs(h - h_ref) / h_ref, "matrix": _rel(ev.matrix, K_ref),
              "phi": _rel(phi, phi_ref)}

    fixed = RBFKernel(bandwidth=h)
    ev_fixed = fixed(X)
    Xc = X - X.mean(axis=0)
    B = np.hstack([G, Xc, np.ones((n, 1))])
    stages = {
        "step": lambda: stein_direction(kernel(X), G),
        "bandwidth": lambda: median_heuristic_from_particles(X),
        "kernel + direction": lambda: stein_direction(fixed(X), G),
        "kernel call": lambda: fixed(X),
        "direction": lambda: stein_direction(ev_fixed, G),
        "tile pass": lambda: _fused_rbf_pass(Xc, h, B, fixed.block_size),
    }
    names = list(stages)
    ms = dict(zip(names, (1e3 * t for t in _per_call([stages[k] for k in names], repeats))))
    ms["assembly"] = max(ms["direction"] - ms["tile pass"], 0.0)
    return {"n": n, "d": d, "ms": ms, "bandwidth_share": ms["bandwidth"] / ms["step"],
            "reference_rel_err": errors,
            "matches_reference": all(e <= REFERENCE_TOL for e in errors.values())}


def solver_split(name: str, n: int, seed: int = 0) -> Dict[str, object]:
    """The default recipe's SVGD phase on a program of ``problems.drake_programs``: steps,
    and the share of the phase's wall time spent in the program's evaluations."""
    from drake_svgd.problems.drake_programs import build
    from drake_svgd.program import ProgramAdapter
    from drake_svgd.stein.drivers import run
    from drake_svgd.stein.finish import apply_all
    from drake_svgd.stein.initial import initial_particles
    from drake_svgd.stein.methods import RECIPES, for_problem

    program = build(name)
    adapter = ProgramAdapter(program.prog)
    rng = np.random.default_rng(seed)
    X0 = (program.draw_starts(n, rng) if program.draw_starts is not None else
          initial_particles(adapter.lower, adapter.upper, None, n, rng, 1.0, None))
    recipe = for_problem(RECIPES["hybrid"], adapter)
    X0, _ = apply_all(recipe.start, adapter, X0, 1e-6, rng)     # outside the timed phase
    parts = recipe.parts(program.alpha)
    spent = [0.0]
    evaluate = adapter.evaluate

    def timed(X, gradients=True):
        start = time.perf_counter()
        try:
            return evaluate(X, gradients)
        finally:
            spent[0] += time.perf_counter() - start

    adapter.evaluate = timed
    out = run(adapter, X0, parts, alpha=program.alpha, budget=recipe.budget, rng=rng)
    wall = out.wall_time
    return {"program": name, "n": n, "steps": out.num_steps, "evaluations": out.num_evaluations,
            "phase_s": wall, "step_ms": 1e3 * wall / max(out.num_steps, 1),
            "evaluation_share": spent[0] / wall, "overhead_share": 1.0 - spent[0] / wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 300, 2000])
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 7])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--json", default=os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "results", "overhead.json"))
    args = ap.parse_args(argv)

    results = [run_case(n, d, args.repeats) for n in args.sizes for d in args.dims]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"One RBF Stein step, time per call (ms, median of {args.repeats} interleaved "
          f"samples; 1-min load {load:.1f} on {os.cpu_count()} CPUs)\n")
    print("| n | d | bandwidth ms | kernel + direction ms | step ms | bandwidth share "
          "| kernel call ms | tile pass ms | assembly ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        m = r["ms"]
        print(f"| {r['n']} | {r['d']} | {m['bandwidth']:.4f} | {m['kernel + direction']:.4f} "
              f"| {m['step']:.4f} | {r['bandwidth_share']:.0%} | {m['kernel call']:.4f} "
              f"| {m['tile pass']:.4f} | {m['assembly']:.4f} |")
    correct = all(r["matches_reference"] for r in results)
    worst = max(max(r["reference_rel_err"].values()) for r in results)
    print(f"\nbandwidth, K and phi vs the straightforward reference: worst relative error "
          f"{worst:.1e} (tolerance {REFERENCE_TOL:g}): {'OK' if correct else 'FAILED'}")

    split = ([solver_split("circle_linear", n) for n in args.sizes]
             + [solver_split("ik_shelf", n) for n in args.sizes if n <= 50])
    print("\nThe solver's step on Drake programs (the default's SVGD phase): the program's "
          "evaluations against the rest\n")
    print("| program | n | steps | evaluations | phase s | ms per step | evaluations share "
          "| everything else |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in split:
        print(f"| {r['program']} | {r['n']} | {r['steps']} | {r['evaluations']} "
              f"| {r['phase_s']:.3f} "
              f"| {r['step_ms']:.2f} | {r['evaluation_share']:.0%} "
              f"| {r['overhead_share']:.0%} |")

    out = {"sizes": args.sizes, "dims": args.dims, "repeats": args.repeats,
           "solver_split": split,
           "python": platform.python_version(), "numpy": np.__version__,
           "cpu_count": os.cpu_count(),
           "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
           "median_max_pairs": MEDIAN_MAX_PAIRS, "reference_tolerance": REFERENCE_TOL,
           "correct": correct, "results": results}
    if args.json:
        write_json(args.json, out)
    return 0 if correct else 1


if __name__ == "__main__":
    sys.exit(main())
