"""The paper's trajectory experiment (Section V-A): diverse obstacle-avoiding 2D paths.

Used by ``drake-svgd trajectory``, by ``examples/trajectory`` and by the tests (small sizes).

What is run, all from the *same* initial particles of a start kind (``"perturbed"``: smooth
random perturbations of the straight line; ``"straight"``: the straight line plus 1e-3
noise, where independent optimisation has to collapse onto few classes):

* SVGD: Q and p x augmented Lagrangian and quadratic penalty, RBF kernel with the median
  heuristic, small initial penalty; our default ``hybrid``;
* independent optimisation: the same Q/augmented-Lagrangian gradient descent with the kernel
  switched off (``kernel="independent"``), and SNOPT and IPOPT from each initial particle on
  the same ``MathematicalProgram``;
* diversity (homotopy classes among the feasible final particles, cost spread) per method;
* gradient steps until convergence over many seeds for the four Q/p x AL/QP permutations;
* an ablation: constant preconditioner ``P = inv(acceleration_hessian())`` against the
  Gauss-Newton metric, each with the displacement and the stationarity inner-loop test.

Our choices (the paper states none of them): ``alpha = 1000``. The cost is a sum of squared
second differences of a path with ``d = 2T`` coordinates; under exp(-alpha f) the mean
excess cost over a local optimum is about ``d / (2 alpha)`` (a Gaussian in d dimensions),
0.02 for T = 20: small beside the spread of good classes (0.03 - 0.3), so the target
concentrates on low-cost paths without being an optimiser. At alpha = 10 the excess is 2,
beyond that spread, so the target does not prefer the good classes. Initial penalty 0.1,
growth 4.

Initial particles are clipped 0.05 inside the workspace box (the builder's perturbed draw
puts some waypoints exactly on it): a particle starting on a bound has its direction there
cut by the projection, which the line search's predicted slope does not see.

Convergence (the step-count study) under one rule for Q/p x AL/QP and the kernel-off run,
``STUDY_RULE``: the ``"gauss_newton"`` preset of ``stein/methods.py`` with
``preconditioner=GaussNewton(H)`` (H this cost's constant Hessian) and its step-free
stationarity test. What made the difference
(the ablation below measures it): with the constant preconditioner P the stiffness of a
grown penalty sets one step size for the soft cost modes too (condition ~ 2 d / (alpha
lambda_min(H))), so the inner loops crawl and the displacement test cannot tell a crawl
from convergence; the per-particle metric gives the stiff normal direction a Newton step,
so a penalty of 1e8 costs no more steps than 0.1. The hybrid keeps the package's default
run (P and the displacement test).

Measured (50 seeds, 20 particles, <= 5000 steps): median steps to convergence Q-AL 1321
(44/50 converged), Q-QP 1061 (49/50), p-AL 654, p-QP 641 (50/50 each); every final path
passed the check. Not the paper's ordering (Q faster than p, AL faster than QP): under this
metric the p direction (the kernel-smoothed gradient of U) is linearised exactly by its
smoothed metric, while the Q direction mixes a smoothed cost force with the particle's own
penalty and its line search accepts shorter steps; with min pooling p-AL is nearly p-QP.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import multistart
from ..diagnostics import first_feasible_step
from ..options import SvgdOptions
from ..problems.trajectory import TrajectoryProblem, make_trajectory_problem
from ..stein.formulations import make_formulation
from ..stein.methods import RECIPES, get_recipe
from ..stein.preconditioners import GaussNewton
from ..stein.stopping import DisplacementTest
from .figures import print_outputs, save_figure, snapshot_picks

__all__ = ["SVGD_METHODS", "PERMUTATIONS", "START_KINDS", "TrajectoryRow", "TrialStats",
           "TrajectoryReport", "run_trajectory", "check_trajectories", "scaled_preconditioner",
           "initial_particles", "format_tables", "plot_outer_iterations",
           "plot_comparison", "plot_steps", "run_steps_study", "format_steps_table",
           "STUDY_RULE", "add_arguments", "run_cli"]

#: (label, method, formulation, kernel) of every SVGD-core run, in table order.
SVGD_METHODS: Tuple[Tuple[str, str, str, str], ...] = (
    ("Q/augmented_lagrangian", "Q", "augmented_lagrangian", "rbf"),
    ("Q/quadratic_penalty", "Q", "quadratic_penalty", "rbf"),
    ("p/augmented_lagrangian", "p", "augmented_lagrangian", "rbf"),
    ("p/quadratic_penalty", "p", "quadratic_penalty", "rbf"),
    ("hybrid/augmented_lagrangian", "hybrid", "augmented_lagrangian", "rbf"),
    ("independent/augmented_lagrangian", "Q", "augmented_lagrangian", "independent"),
)
#: The paper's four permutations for the step-count study (Fig. 3).
PERMUTATIONS: Tuple[Tuple[str, str], ...] = (
    ("Q", "augmented_lagrangian"), ("Q", "quadratic_penalty"),
    ("p", "augmented_lagrangian"), ("p", "quadratic_penalty"))
START_KINDS = ("perturbed", "straight")
CLEARANCE_TOLERANCE = 1e-6
#: What made the difference (Q method, perturbed start): (label, settings).
ABLATION_VARIANTS = (
    ("P = inv(H), displacement test (the hybrid's rule)", {"gauss_newton": False,
                                                           "stationarity": False}),
    ("P = inv(H), stationarity test", {"gauss_newton": False, "stationarity": True}),
    ("Gauss-Newton metric, displacement test", {"gauss_newton": True, "stationarity": False}),
    ("Gauss-Newton metric, stationarity test (STUDY_RULE)", {"gauss_newton": True,
                                                             "stationarity": True}),
)
BOX_INSET = 0.05


@dataclass
class TrajectoryRow:
    """One method from one start kind."""

    start: str
    method: str
    status: str
    feasible_fraction: float
    max_violation: float
    check_passed_fraction: float  # requirement 5: clearance >= margin - 1e-6, exact endpoints
    homotopy_classes: int         # among the final particles that pass the check
    initial_classes: int
    cost_min: float
    cost_median: float
    cost_max: float
    cost_iqr: float
    gradient_steps: Optional[int]
    steps_to_feasible: Optional[int]
    outer_iterations: Optional[int]
    wall_time: float


@dataclass
class TrialStats:
    """Step counts of one permutation over seeds; None = not reached within the budget."""

    method: str
    formulation: str
    steps_to_convergence: List[Optional[int]]
    steps_to_feasible: List[Optional[int]]
    wall_times: List[float]
    checks_passed: List[float] = field(default_factory=list)  # fraction of final paths

    def quartiles(self, which: str) -> Tuple[float, float, float, int]:
        """(q1, median, q3, number reached); unreached trials count as +inf (censored)."""
        values = getattr(self, which)
        arr = np.array([np.inf if v is None else v for v in values], dtype=float)
        reached = int(np.isfinite(arr).sum())
        if arr.size == 0:
            return (np.nan, np.nan, np.nan, 0)
        q1, q2, q3 = np.percentile(arr, [25, 50, 75], method="lower")
        return (float(q1), float(q2), float(q3), reached)


@dataclass
class TrajectoryReport:
    num_particles: int
    num_waypoints: int
    alpha: float
    max_steps: int
    num_trials: int
    rows: List[TrajectoryRow]
    trials: List[TrialStats]
    ablation: List[dict]
    snapshots: Dict[str, List[np.ndarray]] = field(repr=False, default_factory=dict)
    finals: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    figures: Dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"num_particles": self.num_particles, "num_waypoints": self.num_waypoints,
                "alpha": self.alpha, "max_steps": self.max_steps,
                "num_trials": self.num_trials, "rows": [asdict(r) for r in self.rows],
                "trials": [asdict(t) for t in self.trials], "ablation": self.ablation,
                "figures": self.figures}


# --------------------------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------------------------


def scaled_preconditioner(problem: TrajectoryProblem) -> np.ndarray:
    """``inv(H)`` of the acceleration cost, scaled so its largest eigenvalue is 1.

    H has condition number ~3e4 (T = 20); P = inv(H) makes every smoothness mode of the
    cost equally fast. The scale only changes the line search's first trial.
    """
    P = np.linalg.inv(problem.acceleration_hessian())
    P = 0.5 * (P + P.T)
    return P / float(np.linalg.eigvalsh(P).max())


def initial_particles(problem: TrajectoryProblem, n: int, seed: int, kind: str) -> np.ndarray:
    """The builder's initial particles, clipped ``BOX_INSET`` inside the workspace."""
    X = problem.initial_particles(n, np.random.default_rng(seed), kind=kind)
    T = problem.num_waypoints
    lo = np.tile(problem.workspace[0] + BOX_INSET, T)
    hi = np.tile(problem.workspace[1] - BOX_INSET, T)
    return np.clip(X, lo, hi)


def check_trajectories(problem: TrajectoryProblem, X: np.ndarray,
                       tol: float = CLEARANCE_TOLERANCE) -> np.ndarray:
    """(n,) bool: every segment-circle distance >= margin - tol, and exact endpoints.

    The endpoints are constants of the builder: the check is that the full path returned by
    :meth:`TrajectoryProblem.path` starts and ends exactly (``==``) at them, and that every
    waypoint is finite and inside the workspace.
    """
    X = np.asarray(X, dtype=float)
    paths = problem.path(X)
    ends = (np.all(paths[:, 0] == problem.start, axis=1)
            & np.all(paths[:, -1] == problem.goal, axis=1))
    W = X.reshape(X.shape[0], -1, 2)
    inside = (np.all(np.isfinite(X), axis=1)
              & np.all(W >= problem.workspace[0] - tol, axis=(1, 2))
              & np.all(W <= problem.workspace[1] + tol, axis=(1, 2)))
    clear = problem.min_clearance(X) >= -tol
    return ends & inside & clear


def _row(problem, start, label, X_init, X, costs, feasible, violations, status, steps,
         steps_feasible, outer, wall) -> TrajectoryRow:
    ok = check_trajectories(problem, X)
    costs = np.asarray(costs, float)
    q1, q3 = np.percentile(costs, [25, 75])
    return TrajectoryRow(
        start=start, method=label, status=status,
        feasible_fraction=float(np.mean(feasible)), max_violation=float(np.max(violations)),
        check_passed_fraction=float(ok.mean()),
        homotopy_classes=int(problem.count_homotopy_classes(X[ok])) if ok.any() else 0,
        initial_classes=int(problem.count_homotopy_classes(X_init)),
        cost_min=float(costs.min()), cost_median=float(np.median(costs)),
        cost_max=float(costs.max()), cost_iqr=float(q3 - q1), gradient_steps=steps,
        steps_to_feasible=steps_feasible, outer_iterations=outer, wall_time=wall)


#: The one stopping rule and schedule of the four permutations (and the kernel-off run):
#: the name of the preset in ``stein.methods.RECIPES``, run with the direction (Q or p) and
#: formulation of each permutation and ``preconditioner=GaussNewton(H)``, H the acceleration
#: cost's constant Hessian. Every particle moves along M_i^-1 phi_i, M_i the Gauss-Newton
#: linearisation of its direction (``stein/preconditioners.py``);
#: an inner loop has converged when the mean over particles of phi_i . M_i^-1 phi_i (the
#: squared Newton decrement, in nats of the potential U) stays below 1e-3 for 3 steps
#: (at least 10, at most 200 steps per inner loop); the run succeeds when, at the end of a
#: converged inner loop, every particle is feasible to 1e-6; budget 5000 steps. Penalty 0.1,
#: x4 per outer iteration, capped at 1e10 (the p method's kernel-shared gradients leave
#: a violation of ~1e3 / d, so 1e-6 needs d ~ 1e9). Box by projection for Q and p.
STUDY_RULE = "gauss_newton"


def _svgd_options(method, formulation, kernel, alpha, max_steps, preconditioner,
                  record=False, initial_penalty=0.1, problem=None,
                  stationarity: bool = True) -> SvgdOptions:
    """Options of one SVGD run.

    With ``problem`` (and a Q or p method) the run uses ``STUDY_RULE``: the Gauss-Newton
    metric from the cost's Hessian and, if ``stationarity``, the preset's stationarity test
    (else the core's displacement test). Without it, the method's own recipe with the
    constant ``preconditioner`` and penalty ``initial_penalty`` x4 (the ablation's baseline
    and the hybrid).
    """
    if problem is not None and method in ("Q", "p"):
        recipe = RECIPES[STUDY_RULE].replace(direction=method, formulation=formulation)
        return SvgdOptions(
            alpha=alpha, method=recipe, kernel=kernel,
            preconditioner=GaussNewton(problem.acceleration_hessian()),
            stopping=None if stationarity else DisplacementTest(), max_steps=max_steps,
            record_particles=record)
    base = get_recipe(method)
    inherited = {} if isinstance(base.formulation, str) else base.formulation.schedule()
    schedule = {**inherited, "initial_penalty": initial_penalty, "penalty_growth": 4.0}
    recipe = base.replace(formulation=make_formulation(formulation, **schedule))
    return SvgdOptions(alpha=alpha, method=recipe, kernel=kernel,
                       preconditioner=preconditioner, max_steps=max_steps,
                       record_particles=record)


# --------------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------------


def _svgd_row(problem, start, label, X_init, options):
    """One SVGD run of the comparison and its row."""
    from ..solver import SvgdSolver
    t0 = time.perf_counter()
    result = SvgdSolver().Solve(problem.prog, X_init, options)
    wall = time.perf_counter() - t0
    row = _row(problem, start, label, X_init, result.particles, result.costs, result.feasible,
               result.violations, result.status.value, result.num_gradient_steps,
               first_feasible_step(result.history), result.num_outer_iterations, wall)
    return row, result


def _solver_row(problem, start, name, solver, X_s):
    """SNOPT or IPOPT from each start; its row, the solutions and the time per solve."""
    t0 = time.perf_counter()
    solved = multistart.solve_from_starts(problem.prog, X_s, solver)
    X_out, success = solved.solutions, solved.success
    costs = problem.acceleration_cost(X_out)
    per_solve = solved.wall_time / max(1, X_s.shape[0])
    wall = time.perf_counter() - t0
    violations = np.maximum(-problem.min_clearance(X_out), 0.0)
    row = _row(problem, start, name, X_s, X_out, costs, success, violations,
               f"{int(success.sum())}/{len(success)} solved", None, None, None, wall)
    return row, X_out, per_solve


def _ablation_rows(problem, num_particles, seed, alpha, max_steps, say) -> List[dict]:
    """The Q cells with and without the Gauss-Newton metric and the stationarity test."""
    from ..solver import SvgdSolver
    rows = []
    X_init = initial_particles(problem, num_particles, seed, "perturbed")
    for form in ("augmented_lagrangian", "quadratic_penalty"):
        for label, kw in ABLATION_VARIANTS:
            # Same schedule, box and budget; only the metric and the inner test vary.
            options = _svgd_options("Q", form, "rbf", alpha, max_steps, None,
                                    problem=problem, stationarity=kw["stationarity"])
            if not kw["gauss_newton"]:
                options = options.replace(preconditioner=scaled_preconditioner(problem))
            result = SvgdSolver().Solve(problem.prog, X_init, options)
            rows.append({
                "formulation": form, "variant": label,
                "status": result.status.value, "gradient_steps": result.num_gradient_steps,
                "steps_to_feasible": first_feasible_step(result.history),
                "feasible_fraction": float(result.feasible.mean()),
                "max_violation": float(result.violations.max()),
                "cost_median": float(np.median(result.costs)),
                "wall_time": result.wall_time})
            say(f"  ablation Q/{form} {label}: {result.status.value}, "
                f"{result.num_gradient_steps} steps, {result.wall_time:.1f} s")
    return rows


def run_trajectory(num_particles: int = 20, num_waypoints: int = 20, alpha: float = 1000.0,
                   max_steps: int = 5000, num_trials: int = 50,
                   trial_particles: Optional[int] = None,
                   trial_max_steps: Optional[int] = None, seed: int = 0,
                   starts: Sequence[str] = START_KINDS,
                   methods: Sequence[Tuple[str, str, str, str]] = SVGD_METHODS,
                   num_snopt: Optional[int] = None, num_ipopt: Optional[int] = None,
                   ablation: bool = True, preconditioner: bool = True,
                   out_dir: Optional[str] = "results/trajectory", make_figures: bool = True,
                   log=print) -> TrajectoryReport:
    """Run every method from the same initial particles, the step study and the ablation.

    Parameters
    ----------
    num_particles, num_waypoints, alpha, max_steps : size of the main comparison.
    num_trials : seeds of the step-count study (each permutation runs from the same
        particles per seed). ``trial_particles`` / ``trial_max_steps`` default to the main
        sizes.
    num_snopt, num_ipopt : how many initial particles the Drake solvers start from (None =
        all; IPOPT through Python callbacks takes seconds per solve here).
    preconditioner : use ``scaled_preconditioner`` in every SVGD run (the ablation runs the
        Q/augmented-Lagrangian cell both ways regardless).
    """
    problem = make_trajectory_problem(num_waypoints)
    P = scaled_preconditioner(problem) if preconditioner else None
    rows: List[TrajectoryRow] = []
    snapshots: Dict[str, List[np.ndarray]] = {}
    finals: Dict[str, np.ndarray] = {}

    def say(text):
        if log is not None:
            log(text)

    for start in starts:
        X_init = initial_particles(problem, num_particles, seed, start)
        finals[f"{start}/initial"] = X_init
        for label, method, formulation, kernel in methods:
            options = _svgd_options(method, formulation, kernel, alpha, max_steps, P,
                                    record=make_figures, problem=problem)
            row, result = _svgd_row(problem, start, label, X_init, options)
            rows.append(row)
            finals[f"{start}/{label}"] = result.particles
            if make_figures:
                snapshots[f"{start}/{label}"] = [h["particles"] for h in result.history
                                                  if "particles" in h]
            say(f"  {start:9s} {label:32s} {row.status:22s} steps {row.gradient_steps:5d} "
                f"feasible {row.feasible_fraction:.2f} classes {row.homotopy_classes:2d} "
                f"cost median {row.cost_median:.3f} {row.wall_time:.1f} s")
        for name, solver, count in (("SNOPT", "snopt", num_snopt),
                                    ("IPOPT", "ipopt", num_ipopt)):
            if not multistart.available(solver) or count == 0:
                continue
            row, X_out, per_solve = _solver_row(problem, start, name, solver,
                                                X_init if count is None else X_init[:count])
            rows.append(row)
            finals[f"{start}/{name}"] = X_out
            say(f"  {start:9s} {name:32s} {row.status} "
                f"classes {row.homotopy_classes:2d} cost median {row.cost_median:.3f} "
                f"{per_solve:.2f} s per solve")

    trials = run_steps_study(num_trials, trial_particles or num_particles, num_waypoints,
                             alpha, trial_max_steps or max_steps, log=log) if num_trials else []
    ablation_rows = (_ablation_rows(problem, num_particles, seed, alpha, max_steps, say)
                     if ablation else [])

    report = TrajectoryReport(num_particles, num_waypoints, alpha, max_steps, num_trials,
                              rows, trials, ablation_rows, snapshots, finals)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if make_figures:
            for start in starts:
                report.figures[f"outer_{start}"] = str(plot_outer_iterations(
                    report, problem, start, out / f"trajectory_outer_{start}.png"))
                report.figures[f"comparison_{start}"] = str(plot_comparison(
                    report, problem, start, out / f"trajectory_comparison_{start}.png"))
            if num_trials:
                report.figures["steps"] = str(plot_steps(report.trials, report.max_steps,
                                                         out / "trajectory_steps.png"))
        (out / "trajectory.json").write_text(json.dumps(report.to_json(), indent=2))
        (out / "trajectory.md").write_text(format_tables(report))
    return report


def _study_trial(num_particles: int, num_waypoints: int, alpha: float, max_steps: int,
                 seed: int, permutations: Sequence[Tuple[str, str]]) -> List[dict]:
    """One trial of the step study: every permutation from the same particles of ``seed``."""
    from ..solver import SvgdSolver
    problem = make_trajectory_problem(num_waypoints)
    X_init = initial_particles(problem, num_particles, seed, "perturbed")
    out = []
    for method, formulation in permutations:  # interleaved: load drift hits all alike
        options = _svgd_options(method, formulation, "rbf", alpha, max_steps, None,
                                problem=problem)
        result = SvgdSolver().Solve(problem.prog, X_init, options)
        passed = check_trajectories(problem, result.particles)
        out.append({"converged": (result.num_gradient_steps
                                  if result.converged and passed.all() else None),
                    "feasible": first_feasible_step(result.history),
                    "wall_time": result.wall_time, "checks_passed": float(passed.mean())})
    return out


def run_steps_study(num_trials: int = 50, num_particles: int = 20, num_waypoints: int = 20,
                    alpha: float = 1000.0, max_steps: int = 5000, first_seed: int = 1000,
                    json_path: Optional[str] = None, resume: bool = False,
                    permutations: Sequence[Tuple[str, str]] = PERMUTATIONS,
                    workers: int = 1, log=print) -> List[TrialStats]:
    """Item 4: steps until convergence and until every particle is feasible, per permutation.

    Trial k starts every permutation from the same perturbed particles (seed
    ``first_seed + k``) under ``STUDY_RULE``. Every final path is checked
    (``check_trajectories``); a run counts as converged only if the solver reports success
    *and* every path passes. With ``json_path`` the statistics are written after every
    trial (in the order trials finish; ``seeds`` says which); ``resume`` continues a file
    of the same configuration. ``workers > 1`` runs trials in that many processes.
    """
    config = {"num_particles": num_particles, "num_waypoints": num_waypoints, "alpha": alpha,
              "max_steps": max_steps, "first_seed": first_seed, "rule": STUDY_RULE,
              "permutations": [list(p) for p in permutations]}
    stats = {pf: TrialStats(pf[0], pf[1], [], [], [], []) for pf in permutations}
    seeds: List[int] = []
    path = Path(json_path) if json_path is not None else None
    if resume and path is not None and path.exists():
        saved = json.loads(path.read_text())
        if saved.get("config") != config:
            raise ValueError(f"{path} holds a study of another configuration "
                             f"({saved.get('config')}); remove it or drop `resume`")
        for t in saved["trials"]:
            stats[(t["method"], t["formulation"])] = TrialStats(**t)
        seeds = list(saved["seeds"])
    todo = [first_seed + k for k in range(num_trials) if first_seed + k not in seeds]

    def record(seed, results):
        seeds.append(seed)
        for (method, formulation), r in zip(permutations, results):
            s = stats[(method, formulation)]
            s.steps_to_convergence.append(r["converged"])
            s.steps_to_feasible.append(r["feasible"])
            s.wall_times.append(r["wall_time"])
            s.checks_passed.append(r["checks_passed"])
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps({"config": config, "seeds": seeds, "trials": [
                asdict(t) for t in stats.values()]}, indent=1))
            tmp.replace(path)
        if log is not None:
            log(f"  trial {len(seeds)}/{num_trials} (seed {seed}): " + ", ".join(
                f"{m}-{_short(f)} {_fmt(r['converged'])}/{_fmt(r['feasible'])}"
                for (m, f), r in zip(permutations, results))
                + " (steps converged / all feasible)")

    args = (num_particles, num_waypoints, alpha, max_steps)
    if workers <= 1:
        for seed in todo:
            record(seed, _study_trial(*args, seed, permutations))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_study_trial, *args, seed, tuple(permutations)): seed
                       for seed in todo}
            for future in as_completed(futures):
                record(futures[future], future.result())
    return list(stats.values())


def _short(formulation: str) -> str:
    return "AL" if formulation.startswith("aug") else "QP"


# --------------------------------------------------------------------------------------------
# Tables and figures
# --------------------------------------------------------------------------------------------


def _fmt(v, spec="d"):
    return "-" if v is None else format(v, spec)


def format_tables(report: TrajectoryReport) -> str:
    """Markdown: diversity per method and start, step quartiles per permutation, ablation."""
    lines = [
        f"Trajectory (paper V-A): {report.num_particles} particles, T = "
        f"{report.num_waypoints} waypoints, alpha = {report.alpha:g} (our choice), <= "
        f"{report.max_steps} gradient steps. Classes = distinct homotopy classes among the "
        "final particles that pass the check (clearance >= margin - 1e-6, exact endpoints).",
        "",
        "| start | method | status | feasible @1e-6 | check passed | classes (initial) | cost "
        "min / median / max | cost IQR | steps | steps to all feasible | time [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report.rows:
        lines.append(
            f"| {r.start} | {r.method} | {r.status} | {r.feasible_fraction:.2f} | "
            f"{r.check_passed_fraction:.2f} | {r.homotopy_classes} ({r.initial_classes}) | "
            f"{r.cost_min:.3f} / {r.cost_median:.3f} / {r.cost_max:.3f} | {r.cost_iqr:.3f} | "
            f"{_fmt(r.gradient_steps)} | {_fmt(r.steps_to_feasible)} | {r.wall_time:.1f} |")
    if report.trials:
        lines += [""] + format_steps_table(report.trials, report.max_steps)
    if report.ablation:
        lines += ["", "What made the difference (Q method, perturbed start, same schedule, box "
                  "and budget; only the metric and the inner-loop test vary):", "",
                  "| formulation | variant | status | steps | steps to all feasible | feasible "
                  "| max violation | cost median | time [s] |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for a in report.ablation:
            lines.append(
                f"| {a['formulation']} | {a['variant']} | {a['status']} | "
                f"{a['gradient_steps']} | {_fmt(a['steps_to_feasible'])} | "
                f"{a['feasible_fraction']:.2f} | {a['max_violation']:.1e} | "
                f"{a['cost_median']:.3f} | {a['wall_time']:.1f} |")
    return "\n".join(lines) + "\n"


def format_steps_table(trials: Sequence[TrialStats], max_steps: int) -> List[str]:
    """Markdown lines: medians and quartiles of the step-count study per permutation."""
    n = max((len(t.steps_to_convergence) for t in trials), default=0)
    lines = [
        f"Gradient steps over {n} seeds (perturbed start, <= {max_steps} steps; rule: "
        "``STUDY_RULE`` in experiments/trajectory.py). Converged = the solver's success "
        "(every particle feasible to 1e-6 at the end of a converged inner loop) and every "
        "final path passes the clearance check. Quartiles treat a trial that did not get "
        "there as +inf (censored), so 'inf' means more than a quarter / half / three "
        "quarters did not. Steps to all feasible: the first step after which every "
        "particle was feasible.",
        "",
        "| method | formulation | converged | convergence q1 / median / q3 | all feasible "
        "| all feasible q1 / median / q3 | paths passing check | median time [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t in trials:
        c1, c2, c3, nc = t.quartiles("steps_to_convergence")
        f1, f2, f3, nf = t.quartiles("steps_to_feasible")
        k = len(t.steps_to_convergence)
        checks = f"{np.mean(t.checks_passed):.3f}" if t.checks_passed else "-"
        lines.append(
            f"| {t.method} | {t.formulation} | {nc}/{k} | {c1:g} / {c2:g} / {c3:g} | "
            f"{nf}/{k} | {f1:g} / {f2:g} / {f3:g} | {checks} | "
            f"{np.median(t.wall_times) if t.wall_times else float('nan'):.1f} |")
    return lines


def _draw_scene(ax, problem: TrajectoryProblem, paths: np.ndarray, title: str, ok=None):
    import matplotlib.patches as mpatches
    for c, r in zip(problem.centres, problem.radii):
        ax.add_patch(mpatches.Circle(c, r, color="0.6"))
        ax.add_patch(mpatches.Circle(c, r + problem.margin, fill=False, ls=":", color="0.4"))
    for k, p in enumerate(paths):
        bad = ok is not None and not ok[k]
        ax.plot(p[:, 0], p[:, 1], "-", lw=0.8, color="tab:red" if bad else "tab:blue",
                alpha=0.7)
    ax.plot(*problem.start, "ko", ms=3)
    ax.plot(*problem.goal, "ko", ms=3)
    ax.set_xlim(-0.5, 10.5)
    ax.set_ylim(-3.5, 3.5)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=7)
    ax.tick_params(labelsize=5)


def plot_outer_iterations(report: TrajectoryReport, problem: TrajectoryProblem, start: str,
                          path) -> Path:
    """Paper Fig. 2: per SVGD method, the paths at four outer iterations (last = final).

    Red paths fail the clearance check at 1e-6.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys = [k for k in report.snapshots if k.startswith(start + "/")]
    ncols = 4
    fig, axes = plt.subplots(max(1, len(keys)), ncols, figsize=(3.2 * ncols, 2.2 * len(keys)),
                             squeeze=False)
    for i, key in enumerate(keys):
        snaps = report.snapshots[key]
        picks = snapshot_picks(len(snaps), ncols)
        for j in range(ncols):
            ax = axes[i, j]
            if j >= len(picks):
                ax.axis("off")
                continue
            X = snaps[picks[j]]
            ok = check_trajectories(problem, X)
            title = f"{key.split('/', 1)[1]} outer {picks[j]}"
            if j == len(picks) - 1:
                title += f" ({problem.count_homotopy_classes(X[ok]) if ok.any() else 0} cl.)"
            _draw_scene(ax, problem, problem.path(X), title, ok)
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)


def plot_comparison(report: TrajectoryReport, problem: TrajectoryProblem, start: str,
                    path) -> Path:
    """Initial particles and the final paths of every method side by side."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys = [k for k in report.finals if k.startswith(start + "/")]
    ncols = 3
    nrows = int(np.ceil(len(keys) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 2.4 * nrows), squeeze=False)
    rows = {f"{r.start}/{r.method}": r for r in report.rows}
    for ax, key in zip(axes.ravel(), keys):
        X = report.finals[key]
        ok = check_trajectories(problem, X)
        r = rows.get(key)
        title = key.split("/", 1)[1]
        if r is not None:
            title += f": {r.homotopy_classes} classes, median cost {r.cost_median:.3f}"
        _draw_scene(ax, problem, problem.path(X), title, None if r is None else ok)
    for ax in axes.ravel()[len(keys):]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)


def plot_steps(trials: Sequence[TrialStats], max_steps: int, path) -> Path:
    """Box plot of gradient steps per permutation (paper Fig. 3).

    Trials that did not converge are drawn at the budget (marked x) and counted in the label.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, which, title in ((axes[0], "steps_to_convergence", "until convergence"),
                             (axes[1], "steps_to_feasible", "until every particle feasible")):
        data, labels = [], []
        for t in trials:
            values = getattr(t, which)
            arr = np.array([max_steps if v is None else v for v in values], float)
            data.append(arr)
            missed = sum(v is None for v in values)
            labels.append(f"{t.method}-{'AL' if t.formulation.startswith('aug') else 'QP'}"
                          f"\n({missed}/{len(values)} not)")
        ax.boxplot(data)
        ax.set_xticks(range(1, len(labels) + 1), labels)
        for k, (t, arr) in enumerate(zip(trials, data), start=1):
            miss = np.array([v is None for v in getattr(t, which)])
            ax.plot(np.full(miss.sum(), k), arr[miss], "rx", ms=4)
        ax.set_title(f"gradient steps {title}", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="small size: 8 particles, T = 20, 2000 steps, 2 trials (the four "
                             "permutations converge in ~600-1500 steps under STUDY_RULE)")
    parser.add_argument("--num-particles", type=int, default=None)
    parser.add_argument("--num-waypoints", type=int, default=20)
    parser.add_argument("--alpha", type=float, default=1000.0)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--num-ipopt", type=int, default=None,
                        help="initial particles IPOPT starts from (default: all; quick: 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/trajectory")
    parser.add_argument("--steps-study", action="store_true",
                        help="run only the step-count study: Q/p x AL/QP over "
                             "--trials seeds, written to OUT/steps_study.json after every "
                             "trial, then its table and box plot")
    parser.add_argument("--resume", action="store_true",
                        help="with --steps-study: continue OUT/steps_study.json")
    parser.add_argument("--workers", type=int, default=1,
                        help="with --steps-study: trials run in this many processes")


def run_cli(args) -> int:
    quick = args.quick
    n = args.num_particles or (8 if quick else 20)
    steps = args.max_steps or (2000 if quick else 5000)
    trials = args.trials if args.trials is not None else (2 if quick else 50)
    if args.steps_study:
        return _run_steps_study_cli(args, n, steps, trials)
    num_ipopt = args.num_ipopt if args.num_ipopt is not None else (1 if quick else None)
    print(f"drake-svgd trajectory: {n} particles, T = {args.num_waypoints}, alpha "
          f"{args.alpha:g}, <= {steps} steps, {trials} trials")
    start = time.perf_counter()
    report = run_trajectory(num_particles=n, num_waypoints=args.num_waypoints,
                            alpha=args.alpha, max_steps=steps, num_trials=trials,
                            seed=args.seed, num_ipopt=num_ipopt, out_dir=args.out)
    print()
    print(format_tables(report))
    print_outputs(report.figures, args.out, "trajectory", start)
    return 0


def _run_steps_study_cli(args, n: int, steps: int, trials: int) -> int:
    out = Path(args.out)
    json_path = out / "steps_study.json"
    print(f"drake-svgd trajectory --steps-study: {trials} trials x {len(PERMUTATIONS)} "
          f"permutations, {n} particles, T = {args.num_waypoints}, <= {steps} steps; "
          f"writing {json_path} after every trial")
    start = time.perf_counter()
    stats = run_steps_study(trials, n, args.num_waypoints, args.alpha, steps,
                            json_path=str(json_path), resume=args.resume,
                            workers=args.workers)
    table = "\n".join(format_steps_table(stats, steps)) + "\n"
    (out / "steps_study.md").write_text(table)
    figure = plot_steps(stats, steps, out / "trajectory_steps_study.png")
    print()
    print(table)
    print(f"figure: {figure}\ntable: {out / 'steps_study.md'}, json: {json_path}\n"
          f"total {time.perf_counter() - start:.0f} s")
    return 0
