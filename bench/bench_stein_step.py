#!/usr/bin/env python
"""Benchmark one SVGD step of drake_svgd's RBF kernel against a straightforward numpy version.

One "step" is everything the Stein update needs given particles ``X`` (n, d) and
``G = grad log p(X)``: squared distances, median-heuristic bandwidth, kernel matrix, and the
attractive (``K @ G``) and repulsive (summed kernel gradient) terms, ending with ``phi``.

Timed in the same run, interleaved (A B A B ...) so machine-load drift hits both alike:

* ``drake_svgd``: ``stein_direction(RBFKernel()(X), G)``;
* ``naive``: the textbook numpy formulation -- the full (n, n, d) difference tensor, squared
  distances from it, ``np.median`` over all off-diagonal entries, ``K = exp(-D / h)`` and
  ``phi = (K @ G + sum_j (2/h) (x_i - x_j) K_ij) / n`` through the tensor.

Correctness: drake_svgd's ``phi`` is compared with the naive one (loose tolerance, since above
``MEDIAN_MAX_PAIRS`` pairs drake_svgd takes the median over a subsample), and a drake_svgd run
with ``RBFKernel(bandwidth=h_naive)`` must match the naive ``phi`` to 1e-10 (relative to
``max |phi|``).

The components of drake_svgd's step (distances, median, exp, repulsion matmul, attractive
matmul) are also timed, so it is visible what dominates. Reported times are the median of
``--repeats`` repeats.

Usage::

    python bench/bench_stein_step.py [--sizes 2000] [--dims 2 7] [--repeats 7]
                                     [--json bench/results/stein_step.json]
                                     [--blas-threads N]

On a loaded, shared 2-core machine OpenBLAS's threaded small-k products (X @ X.T with d = 2)
slow down badly; ``--blas-threads 1`` pins BLAS to one thread for a second opinion. The
thread setting and the load average are written to the JSON.

A third, interleaved column times a prototype of a proposed change to kernels.py (tiled,
fused, symmetric construction of K; see ``proto_rbf``); it is checked against drake_svgd to
1e-10 and, at fixed h, against the naive step to 1e-10. drake_svgd itself is not changed.

Target (issue): drake_svgd >= 5x faster than the naive formulation at n = 2000, d = 2 and 7.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Callable, Dict, List


def _early_blas_threads(argv) -> None:
    """``--blas-threads N`` must act before numpy loads OpenBLAS, so it is read here."""
    for k, a in enumerate(argv):
        val = a.split("=", 1)[1] if a.startswith("--blas-threads=") else (
            argv[k + 1] if a == "--blas-threads" and k + 1 < len(argv) else None)
        if val is not None:
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[var] = val


_early_blas_threads(sys.argv[1:])

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from drake_svgd.stein.kernels import (  # noqa: E402
    MEDIAN_MAX_PAIRS,
    RBFKernel,
    median_heuristic,
    pairwise_squared_distances,
    stein_direction,
)

TARGET_SPEEDUP = 5.0
TARGET_N = 2000
FIXED_H_TOL = 1e-10       # drake_svgd with h = h_naive vs naive, relative to max |phi|
HEURISTIC_TOL = 5e-2      # drake_svgd (subsampled median) vs naive (exact median), same scale


# ----------------------------------------------------------------------------------------
# The naive reference.
# ----------------------------------------------------------------------------------------
def naive_step(X: np.ndarray, G: np.ndarray, factor: float = 1.0):
    """Textbook SVGD step through the (n, n, d) difference tensor. Returns (phi, h)."""
    n = X.shape[0]
    diff = X[:, None, :] - X[None, :, :]              # diff[i, j] = x_i - x_j
    D = np.sum(diff ** 2, axis=-1)
    off_diag = D[~np.eye(n, dtype=bool)]
    med = np.median(off_diag)
    h = factor * med / np.log(n + 1.0)
    K = np.exp(-D / h)
    repulsion = np.sum((2.0 / h) * diff * K[:, :, None], axis=1)
    phi = (K @ G + repulsion) / n
    return phi, float(h)


# ----------------------------------------------------------------------------------------
# Prototype of the proposed kernels.py change (NOT used by drake_svgd; kernels.py is owned
# elsewhere). Same kernel, same bandwidth rule, same pair subset for the median:
#  * the median's sampled pair distances come straight from X (||x_i - x_{i+s}||^2 for the
#    same shifts s as kernels._pair_sample), so no n^2 pass is needed before h is known;
#  * K is built in B x B tiles that stay in cache: the Gram tile, scaling, clamp and exp are
#    fused per tile, only the upper triangle is exponentiated (K is symmetric; the lower
#    tile is a transposed copy), and K @ [X, 1] (repulsion and row sums) is accumulated per
#    tile -- one n^2 write of K instead of ~10 full passes and two fresh 32 MB temporaries.
# ----------------------------------------------------------------------------------------
def _sampled_pair_sqdist(X: np.ndarray, max_pairs: int = MEDIAN_MAX_PAIRS) -> np.ndarray:
    n = X.shape[0]
    if n * (n - 1) // 2 <= max_pairs:
        i, j = np.triu_indices(n, k=1)
        diff = X[i] - X[j]
        return np.einsum("ij,ij->i", diff, diff)
    num_shifts = max(1, max_pairs // n)
    shifts = np.unique(np.linspace(1, n // 2, num_shifts).astype(int))
    rows = np.arange(n)
    diff = X[None, :, :] - X[(rows[None, :] + shifts[:, None]) % n]
    return np.einsum("ijk,ijk->ij", diff, diff).ravel()


def proto_median_heuristic(X: np.ndarray, factor: float = 1.0) -> float:
    n = X.shape[0]
    if n < 2:
        return 1.0
    pairs = _sampled_pair_sqdist(X)
    k = pairs.size // 2
    med = float(np.partition(pairs, k)[k]) if pairs.size % 2 else float(
        0.5 * np.sum(np.partition(pairs, [k - 1, k])[k - 1:k + 1]))
    if not np.isfinite(med) or med <= 0.0:
        return 1.0
    return factor * med / np.log(n + 1.0)


def proto_rbf(X: np.ndarray, h=None, factor: float = 1.0, block: int = 192):
    """(K, repulsion, h) exactly as RBFKernel returns them, built tile by tile."""
    n, d = X.shape
    if h is None:
        h = proto_median_heuristic(X, factor)
    a = 2.0 / h
    s = np.einsum("ij,ij->i", X, X) * (-1.0 / h)       # exponent = a x_i.x_j + s_i + s_j
    XA = np.empty((n, d + 1))
    XA[:, :d] = X
    XA[:, d] = 1.0
    KXA = np.zeros((n, d + 1))                         # [K @ X, K.sum(axis=1)]
    K = np.empty((n, n))
    buf = np.empty(block * block)
    for i0 in range(0, n, block):
        i1 = min(i0 + block, n)
        for j0 in range(i0, n, block):
            j1 = min(j0 + block, n)
            T = buf[:(i1 - i0) * (j1 - j0)].reshape(i1 - i0, j1 - j0)
            np.dot(X[i0:i1], X[j0:j1].T, out=T)
            T *= a
            T += s[i0:i1, None]
            T += s[None, j0:j1]
            np.minimum(T, 0.0, out=T)                  # = max(D, 0) in kernels.py
            if i0 == j0:
                np.fill_diagonal(T, 0.0)
            np.exp(T, out=T)
            K[i0:i1, j0:j1] = T
            KXA[i0:i1] += T @ XA[j0:j1]
            if j0 != i0:
                K[j0:j1, i0:i1] = T.T
                KXA[j0:j1] += T.T @ XA[i0:i1]
    repulsion = a * (X * KXA[:, d:] - KXA[:, :d])
    return K, repulsion, float(h)


def proto_step(X: np.ndarray, G: np.ndarray) -> np.ndarray:
    K, repulsion, _ = proto_rbf(X)
    return (K @ G + repulsion) / X.shape[0]


def drake_step(X: np.ndarray, G: np.ndarray, kernel: RBFKernel = RBFKernel()) -> np.ndarray:
    return stein_direction(kernel(X), G)


# ----------------------------------------------------------------------------------------
# Timing helpers.
# ----------------------------------------------------------------------------------------
def _interleaved(fns: List[Callable[[], object]], repeats: int, warmup: int = 1
                 ) -> List[List[float]]:
    """Wall times (s) of each function, run alternately (A B A B ...) ``repeats`` times."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    times: List[List[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return times


def _ms(ts: List[float]) -> float:
    return 1e3 * float(np.median(ts))


def _components(X: np.ndarray, G: np.ndarray, repeats: int) -> Dict[str, float]:
    """Median ms of each stage of drake_svgd's RBF step, each on its own precomputed input."""
    n = X.shape[0]
    D = pairwise_squared_distances(X)
    h = median_heuristic(D)
    K = np.exp(D * (-1.0 / h))
    out = np.empty_like(D)
    stages = {
        "distances": lambda: pairwise_squared_distances(X),
        "median": lambda: median_heuristic(D),
        # as in RBFKernel: D * (-1/h) into a fresh temporary, exp into an existing buffer
        "scale+exp": lambda: np.exp(D * (-1.0 / h), out=out),
        "repulsion (K.sum, K@X)": lambda: (2.0 / h) * (X * K.sum(axis=1)[:, None] - K @ X),
        "attractive (K@G) + /n": lambda: (K @ G + X) / n,
    }
    names = list(stages)
    times = _interleaved([stages[k] for k in names], repeats)
    return {k: _ms(t) for k, t in zip(names, times)}


def _problem(n: int, d: int, seed: int = 0):
    """Particles from a slightly anisotropic Gaussian; target N(mu, diag(s^2))."""
    rng = np.random.default_rng(seed)
    scale = np.linspace(0.5, 2.0, d)
    X = rng.standard_normal((n, d)) * scale + 0.3
    mu = np.linspace(-1.0, 1.0, d)
    G = -(X - mu) / scale ** 2
    return X, G


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def run_case(n: int, d: int, repeats: int) -> Dict[str, object]:
    X, G = _problem(n, d)
    n = X.shape[0]

    # Correctness first.
    phi_naive, h_naive = naive_step(X, G)
    k_eval = RBFKernel()(X)
    phi_drake = stein_direction(k_eval, G)
    phi_fixed = stein_direction(RBFKernel(bandwidth=h_naive)(X), G)
    err_heur = _rel_err(phi_drake, phi_naive)
    err_fixed = _rel_err(phi_fixed, phi_naive)
    h_rel = abs(k_eval.bandwidth - h_naive) / h_naive
    # prototype: same phi as drake_svgd (same pair subset), and naive-exact at fixed h
    K_p, rep_p, h_p = proto_rbf(X)
    err_proto = _rel_err((K_p @ G + rep_p) / n, phi_drake)
    K_pf, rep_pf, _ = proto_rbf(X, h=h_naive)
    err_proto_fixed = _rel_err((K_pf @ G + rep_pf) / n, phi_naive)
    del K_p, K_pf

    t_drake, t_naive, t_proto = _interleaved(
        [lambda: drake_step(X, G), lambda: naive_step(X, G), lambda: proto_step(X, G)],
        repeats)
    drake_ms, naive_ms, proto_ms = _ms(t_drake), _ms(t_naive), _ms(t_proto)
    comps = _components(X, G, repeats)
    return {
        "n": n,
        "d": d,
        "drake_svgd_ms": drake_ms,
        "naive_ms": naive_ms,
        "speedup": naive_ms / drake_ms,
        "drake_svgd_ms_all": [1e3 * t for t in t_drake],
        "naive_ms_all": [1e3 * t for t in t_naive],
        "bandwidth_drake": k_eval.bandwidth,
        "bandwidth_naive": h_naive,
        "bandwidth_rel_diff": h_rel,
        "phi_rel_err_heuristic": err_heur,
        "phi_rel_err_fixed_h": err_fixed,
        "fixed_h_match": err_fixed <= FIXED_H_TOL,
        "heuristic_match": err_heur <= HEURISTIC_TOL,
        "components_ms": comps,
        "prototype_ms": proto_ms,
        "prototype_speedup_vs_naive": naive_ms / proto_ms,
        "prototype_ms_all": [1e3 * t for t in t_proto],
        "prototype_bandwidth_rel_diff_vs_drake": abs(h_p - k_eval.bandwidth) / k_eval.bandwidth,
        "prototype_phi_rel_err_vs_drake": err_proto,
        "prototype_phi_rel_err_fixed_h_vs_naive": err_proto_fixed,
        "prototype_match": err_proto <= 1e-10 and err_proto_fixed <= FIXED_H_TOL,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[TARGET_N])
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 7])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--blas-threads", type=int, default=None,
                    help="set OPENBLAS/OMP/MKL_NUM_THREADS before numpy loads (default: "
                         "leave the environment alone)")
    ap.add_argument("--json", default=os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "results", "stein_step.json"))
    args = ap.parse_args(argv)

    results = []
    for n in args.sizes:
        for d in args.dims:
            r = run_case(n, d, args.repeats)
            results.append(r)
            print(f"n={n} d={d}: h drake={r['bandwidth_drake']:.6g} naive="
                  f"{r['bandwidth_naive']:.6g} (rel diff {r['bandwidth_rel_diff']:.2e}); "
                  f"phi rel err: heuristic {r['phi_rel_err_heuristic']:.2e}, "
                  f"fixed h {r['phi_rel_err_fixed_h']:.2e}; prototype vs drake_svgd "
                  f"{r['prototype_phi_rel_err_vs_drake']:.2e}, prototype fixed h vs naive "
                  f"{r['prototype_phi_rel_err_fixed_h_vs_naive']:.2e}", file=sys.stderr)

    blas = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nOne SVGD step (median of {args.repeats} interleaved repeats; "
          f"OPENBLAS_NUM_THREADS={blas}, 1-min load {load:.1f} on {os.cpu_count()} CPUs)\n")
    print("| n | d | drake_svgd ms | naive ms | speed-up |")
    print("|---:|---:|---:|---:|---:|")
    for r in results:
        print(f"| {r['n']} | {r['d']} | {r['drake_svgd_ms']:.2f} | {r['naive_ms']:.2f} "
              f"| {r['speedup']:.2f}x |")

    print("\nPrototype of the proposed kernels.py change (tiled, fused, symmetric; "
          "same interleaved run)\n")
    print("| n | d | prototype ms | vs naive | vs drake_svgd now |")
    print("|---:|---:|---:|---:|---:|")
    for r in results:
        print(f"| {r['n']} | {r['d']} | {r['prototype_ms']:.2f} "
              f"| {r['prototype_speedup_vs_naive']:.2f}x "
              f"| {r['drake_svgd_ms'] / r['prototype_ms']:.2f}x |")

    names = list(results[0]["components_ms"])
    print("\ndrake_svgd step components (ms, median; each stage timed separately)\n")
    print("| n | d | " + " | ".join(names) + " | sum | full step |")
    print("|---:|---:|" + "---:|" * (len(names) + 2))
    for r in results:
        c = r["components_ms"]
        print(f"| {r['n']} | {r['d']} | " + " | ".join(f"{c[k]:.2f}" for k in names)
              + f" | {sum(c.values()):.2f} | {r['drake_svgd_ms']:.2f} |")

    target_cases = [r for r in results if r["n"] == TARGET_N]
    target_met = bool(target_cases) and all(r["speedup"] >= TARGET_SPEEDUP
                                            for r in target_cases)
    correct = all(r["fixed_h_match"] and r["heuristic_match"] and r["prototype_match"]
                  for r in results)
    print(f"\ncorrectness (fixed-h phi within {FIXED_H_TOL:g}, heuristic phi within "
          f"{HEURISTIC_TOL:g}, prototype = drake_svgd within 1e-10): "
          f"{'OK' if correct else 'FAILED'}")
    if target_cases:
        print(f"target >= {TARGET_SPEEDUP:g}x at n = {TARGET_N}: "
              f"{'met' if target_met else 'NOT met'}")

    out = {
        "sizes": args.sizes,
        "dims": args.dims,
        "repeats": args.repeats,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "blas_threads_env": {v: os.environ.get(v) for v in
                             ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")},
        "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "target_speedup": TARGET_SPEEDUP,
        "target_met": target_met,
        "correct": correct,
        "results": results,
    }
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.json}")
    return 0 if correct else 1


if __name__ == "__main__":
    sys.exit(main())
