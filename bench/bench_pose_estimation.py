"""Where a Stein ICP step spends its time, and a faster SE(3) kernel construction.

Times, at n poses and the experiment's subset size, interleaved A B A B in one run:

* ``nn``: the cKDTree query of the ICP cost (all n * N transformed model points at once);
* ``cost``: the whole ICP cost with its gradient (``PoseProblem.cost_batch``, NN included);
* ``kernel``: ``SE3Kernel()(X)`` (n^2 rotation matrices and their logs);
* ``kernel_quaternion``: a prototype with the same output that takes the pair logs from
  unit quaternions: ``cos(theta_ij / 2) = |q_i . q_j|`` for all pairs is one (n, 4) x (4, n)
  product, and the vector part of ``q_i^* q_j`` is three outer products and a cross
  product, instead of n^2 3x3 products, traces and the SO(3) log's branches;

on two particle sets: ``broad`` (the experiment's initial draw) and ``near`` (poses within
a few mm of the truth, upright, any yaw: the state the run spends most steps in). Prints a
markdown table and writes JSON (default ``bench/results/pose_estimation.json``).

    python bench/bench_pose_estimation.py [--n 300] [--repeats 5] [--json PATH]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from drake_svgd.problems.pose_estimation import (make_pose_problem, render_scene_cloud,
                                                 sample_model_cloud)
from drake_svgd.stein.se3_kernel import (KernelEvaluation, SE3Kernel, median_bandwidth,
                                         right_jacobian, rotation_from_axis_angle)


def quaternions(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of scaled axis-angles r (n, 3)."""
    theta = np.linalg.norm(r, axis=1)
    half = 0.5 * theta
    small = theta < 1e-8
    factor = np.where(small, 0.5 - theta**2 / 48, np.sin(half) / np.where(small, 1.0, theta))
    return np.column_stack([np.cos(half), factor[:, None] * r])


def quaternion_pair_logs(r: np.ndarray) -> np.ndarray:
    """``Log(R_i^T R_j)`` for all pairs (n, n, 3), from quaternions."""
    q = quaternions(r)
    w, v = q[:, 0], q[:, 1:]
    # q_i^* q_j = (w_i w_j + v_i . v_j,  w_i v_j - w_j v_i - v_i x v_j)
    scalar = np.outer(w, w) + v @ v.T
    vec = (w[:, None, None] * v[None, :, :] - w[None, :, None] * v[:, None, :]
           - np.cross(v[:, None, :], v[None, :, :]))
    sign = np.where(scalar < 0, -1.0, 1.0)         # the shorter of q and -q
    scalar = scalar * sign
    vec = vec * sign[..., None]
    s = np.linalg.norm(vec, axis=-1)
    theta = 2.0 * np.arctan2(s, scalar)
    small = s < 1e-12
    ratio = np.where(small, 2.0 / np.maximum(scalar, 1e-300), theta / np.where(small, 1.0, s))
    return ratio[..., None] * vec


def quaternion_kernel(X: np.ndarray, rotation_weight: float = 1.0,
                      translation_weight: float = 100.0) -> KernelEvaluation:
    """SE3Kernel's output through :func:`quaternion_pair_logs` (same formulas otherwise)."""
    p = X[:, :3]
    omega = quaternion_pair_logs(X[:, 3:])
    dp = p[None, :, :] - p[:, None, :]
    D2 = (rotation_weight * np.einsum("ija,ija->ij", omega, omega)
          + translation_weight * np.einsum("ija,ija->ij", dp, dp))
    h = median_bandwidth(D2)
    K = np.exp(-D2 / h)
    rep_p = -(2.0 * translation_weight / h) * (K @ p - K.sum(axis=1)[:, None] * p)
    Jr = right_jacobian(X[:, 3:])
    rep_r = -(2.0 * rotation_weight / h) * np.einsum("ij,jba,ijb->ia", K, Jr, omega)
    return KernelEvaluation(K, np.concatenate([rep_p, rep_r], axis=1), float(h))


def _time(fn, repeats: int) -> float:
    best = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best.append(time.perf_counter() - start)
    return float(np.median(best))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--subset-size", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--translation-weight", type=float, default=1e4)
    parser.add_argument("--json", default="bench/results/pose_estimation.json")
    args = parser.parse_args(argv)

    scene, metadata = render_scene_cloud(0)
    model = sample_model_cloud(2000, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    problem = make_pose_problem(scene, model, subset_size=args.subset_size, rng=rng,
                                outlier_cost="d_max", X_WO_true=metadata.X_WO)
    n = args.n
    broad = problem.initial_particles(n, np.random.default_rng(3), kind="broad")
    near = np.zeros((n, 6))
    near[:, :3] = metadata.p_WO + rng.normal(scale=[0.004, 0.004, 0.003], size=(n, 3))
    near[:, 2] = np.maximum(near[:, 2], problem.table_height)
    near[:, 5] = rng.uniform(-np.pi, np.pi, n)
    kernel = SE3Kernel(translation_weight=args.translation_weight)

    rows = []
    for label, X in (("broad", broad), ("near", near)):
        ours, proto = kernel(X), quaternion_kernel(X, translation_weight=args.translation_weight)
        agreement = float(max(np.abs(ours.matrix - proto.matrix).max(),
                              np.abs(ours.repulsion - proto.repulsion).max()
                              / max(1.0, np.abs(ours.repulsion).max())))
        points = (np.einsum("kab,mb->kma", rotation_from_axis_angle(X[:, 3:]),
                            problem.model_subset) + X[:, None, :3]).reshape(-1, 3)
        timings = {"nn": [], "cost": [], "kernel": [], "kernel_quaternion": []}
        for _ in range(args.repeats):  # interleaved: load drift hits every column alike
            timings["nn"].append(_time(lambda: problem.kdtree.query(
                points, k=1, distance_upper_bound=problem.d_max), 1))
            timings["cost"].append(_time(lambda: problem.cost_batch(X), 1))
            timings["kernel"].append(_time(lambda: kernel(X), 1))
            timings["kernel_quaternion"].append(_time(lambda: quaternion_kernel(
                X, translation_weight=args.translation_weight), 1))
        med = {k: float(np.median(v)) for k, v in timings.items()}
        rows.append({"particles": label, "n": n, "nn_points": int(points.shape[0]),
                     **{f"{k}_s": v for k, v in med.items()},
                     "nn_us_per_point": 1e6 * med["nn"] / points.shape[0],
                     "kernel_speedup": med["kernel"] / med["kernel_quaternion"],
                     "max_abs_difference": agreement})

    print(f"Stein ICP step components, n = {n}, subset {args.subset_size} points, scene "
          f"{scene.shape[0]} points (median of {args.repeats}, interleaved)\n")
    print("| particles | NN [s] (us/point) | cost incl. NN [s] | SE3Kernel [s] "
          "| quaternion kernel [s] | kernel speed-up | max difference |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['particles']} | {r['nn_s']:.3f} ({r['nn_us_per_point']:.1f}) | "
              f"{r['cost_s']:.3f} | {r['kernel_s']:.3f} | {r['kernel_quaternion_s']:.3f} | "
              f"{r['kernel_speedup']:.1f}x | {r['max_abs_difference']:.1e} |")
    print("\nA step evaluates the cost twice when `before_step` is set (after the step, and "
          "again on the new subset), so NN per step is twice the NN column.")
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"rows": rows}, indent=2))
    print(f"json: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
