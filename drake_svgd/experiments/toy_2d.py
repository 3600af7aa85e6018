"""The paper's 2D experiment: EMD to rejection samples for Q and p x four formulations.

Used by ``drake-svgd toy2d``, by ``examples/toy_2d`` and by the tests (at a small size).
alpha = 1 and the box [-2, 2]^2 are our choices (the paper states neither).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ..diagnostics import emd, mean_emd, noise_floor
from ..options import SvgdOptions
from ..problems.toy_2d import make_toy_2d_problem, rejection_sample
from ..stein.finish import InteriorStart
from ..stein.stopping import StationarityTest
from .figures import save_figure, snapshot_picks

__all__ = ["PAPER_EMD", "DEFAULT_CELLS", "Toy2dRow", "Toy2dReport", "run_toy_2d",
           "format_table", "format_schedule", "plot_toy_2d", "cell_options", "CELL_STOPPING",
           "expected_cost", "ProgressLines"]

#: EMDs the paper reports with 2000 particles (Section IV).
PAPER_EMD: Dict[Tuple[str, str], float] = {
    ("Q", "augmented_lagrangian"): 0.155, ("Q", "log_barrier"): 0.222,
    ("Q", "relaxed_log_barrier"): 0.231, ("Q", "quadratic_penalty"): 0.201,
    ("p", "augmented_lagrangian"): 0.089, ("p", "log_barrier"): 0.170,
    ("p", "relaxed_log_barrier"): 0.134, ("p", "quadratic_penalty"): 0.089,
}
FORMULATION_ORDER = ("augmented_lagrangian", "log_barrier", "relaxed_log_barrier",
                     "quadratic_penalty")
#: The paper's eight cells, then our default method.
DEFAULT_CELLS: Tuple[Tuple[str, str], ...] = tuple(
    (m, f) for m in ("Q", "p") for f in FORMULATION_ORDER) + (
    ("hybrid", "augmented_lagrangian"), ("hybrid", "quadratic_penalty"))
#: Inner-loop test per method, where it differs from the recipe's (the paper says only "until
#: converged"): Q's per-particle penalties keep particles moving by amounts a displacement
#: test never calls quiet, so Q stops on the Stein direction's stationarity; p keeps the
#: displacement test, the default its own recipe's test (docs/measurements.md has both runs).
CELL_STOPPING: Dict[str, object] = {"Q": StationarityTest(1e-3)}


@dataclass
class Toy2dRow:
    method: str
    formulation: str
    emd: float
    emd_over_floor: float
    feasible_fraction: float
    max_violation: float
    gradient_steps: int
    outer_iterations: int
    wall_time: float
    status: str
    paper_emd: Optional[float]
    inner_test: str = ""
    cpu_time: float = 0.0
    emd_time: float = 0.0


@dataclass
class Toy2dReport:
    num_particles: int
    alpha: float
    noise_floor: float
    rows: List[Toy2dRow]
    reference: np.ndarray = field(repr=False)
    snapshots: Dict[str, List[np.ndarray]] = field(repr=False, default_factory=dict)
    figure: Optional[str] = None
    schedule: List[dict] = field(default_factory=list)
    wall_time: float = 0.0

    def to_json(self) -> dict:
        return {"num_particles": self.num_particles, "alpha": self.alpha,
                "noise_floor": self.noise_floor, "rows": [asdict(r) for r in self.rows],
                "figure": self.figure, "wall_time": self.wall_time,
                "schedule": self.schedule}


def run_toy_2d(num_particles: int = 2000, alpha: float = 1.0, num_reference_sets: int = 4,
               seed: int = 0, max_steps: int = 2000,
               cells: Sequence[Tuple[str, str]] = DEFAULT_CELLS,
               out_dir: Optional[str] = "results/toy_2d", make_figure: bool = True,
               verbose: bool = False, log=print, workers: Optional[int] = None) -> Toy2dReport:
    """Run every (method, formulation) cell from the same initial draw and score it.

    The EMD of each cell is averaged over ``num_reference_sets`` independent rejection sets
    of ``num_particles`` samples; the noise floor is the mean EMD between those sets.

    The cells are independent, so they run in ``workers`` processes (default
    ``os.cpu_count()``; 1 runs them here, one after another). Each worker builds the
    program itself (a MathematicalProgram cannot be pickled) and scores its cell against
    the reference sets; the noise floor's pairs are computed there too. Every solve and
    EMD runs with BLAS on one thread (here as in the workers), so the numbers do not
    depend on ``workers``. ``log`` gets one line per cell as it finishes, a total, and the
    pool's schedule (which worker ran which cell when; also in the report and its JSON).
    ``verbose`` adds each cell's progress, a line every few seconds.
    The workers are spawned, so a script calling this with ``workers > 1`` keeps its work
    under ``if __name__ == "__main__"`` (each worker imports the script that started it).
    """
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"`workers` must be at least 1, got {workers}")
    if num_reference_sets < 2:
        raise ValueError("`num_reference_sets` needs at least two independent sets (the "
                         "noise floor is the EMD between them)")
    start = time.perf_counter()
    started = time.time()
    rng = np.random.default_rng(10_000 + seed)
    references = [rejection_sample(num_particles, rng, alpha) for _ in range(num_reference_sets)]
    pairs = [(i, j) for i in range(len(references)) for j in range(i + 1, len(references))]
    settings = (num_particles, alpha, seed, max_steps, make_figure, verbose)
    results: Dict[Tuple[str, str], _CellResult] = {}

    def report_cell(cell: _CellResult) -> None:
        results[(cell.method, cell.formulation)] = cell
        if log is not None:
            log(f"  [{len(results)}/{len(cells)}] {cell.method:6s} {cell.formulation:21s} "
                f"EMD {cell.emd:.3f} feasible {cell.feasible_fraction:.3f} steps "
                f"{cell.gradient_steps} {cell.wall_time:.1f} s solve + {cell.emd_time:.1f} s "
                f"EMD ({cell.cpu_time:.1f} s CPU)")

    if workers == 1:
        with _one_blas_thread():
            for method, formulation in cells:
                report_cell(_run_cell(method, formulation, *settings, references))
            floor = noise_floor(references)
    else:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        # spawn: a fresh interpreter per worker, so none of this process's state (pydrake
        # objects, BLAS thread pools) is copied into it.
        with ProcessPoolExecutor(min(workers, len(cells) or 1),
                                 mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker) as pool:
            # Longest first (LPT): the p cells that run their whole budget start at once
            # and the short cells fill in behind them; the noise floor's pairs, the
            # shortest jobs, come last, where a worker would otherwise wait for the other.
            order = sorted(cells, key=lambda c: -expected_cost(*c))
            pending = {pool.submit(_run_cell, m, f, *settings, references) for m, f in order}
            floor_futures = [pool.submit(emd, references[i], references[j]) for i, j in pairs]
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    report_cell(future.result())
            floor = float(np.mean([f.result() for f in floor_futures]))
    rows = [results[c].row(floor) for c in cells]
    snapshots = {f"{m}/{f}": results[(m, f)].snapshots for m, f in cells}
    report = Toy2dReport(num_particles, alpha, floor, rows, references[0], snapshots,
                         schedule=_schedule([results[c] for c in cells], started),
                         wall_time=time.perf_counter() - start)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if make_figure:
            report.figure = str(plot_toy_2d(report, out / "toy_2d.png"))
        (out / "toy_2d.json").write_text(json.dumps(report.to_json(), indent=2))
        (out / "toy_2d.md").write_text(format_table(report))
    if log is not None:
        log(f"  {len(cells)} cells in {report.wall_time:.1f} s on {workers} "
            f"worker{'s' if workers > 1 else ''} (solves {sum(r.wall_time for r in rows):.1f} s, "
            f"EMDs {sum(results[c].emd_time for c in cells):.1f} s, CPU "
            f"{sum(r.cpu_time for r in rows):.1f} s); noise floor {floor:.3f}")
        log("  " + format_schedule(report.schedule))
    return report


#: CPU seconds of each cell at 2000 particles, with its EMDs: the p cells run their whole
#: 2000-step budget but for the log barrier (about 370 steps), the default about 1540 steps,
#: Q 190-420 steps. Only the order matters: the pool starts the long cells first.
_EXPECTED_COST = {"p": 28.0, ("p", "log_barrier"): 6.0, "hybrid": 19.0, "Q": 4.0,
                  ("Q", "log_barrier"): 6.0, ("Q", "relaxed_log_barrier"): 6.0}


def expected_cost(method: str, formulation: str) -> float:
    """A cell's expected cost, for the pool's longest-first order (unknown cells: 1)."""
    return _EXPECTED_COST.get((method, formulation), _EXPECTED_COST.get(method, 1.0))


def _schedule(cells: Sequence["_CellResult"], started: float) -> List[dict]:
    """Which worker ran each cell, from when to when (seconds from the job's start)."""
    workers = {pid: k for k, pid in enumerate(sorted({c.worker for c in cells},
                                                     key=lambda p: min(c.started for c in cells
                                                                       if c.worker == p)))}
    return [{"cell": f"{c.method}/{c.formulation}", "worker": workers[c.worker],
             "start": round(c.started - started, 2), "end": round(c.finished - started, 2)}
            for c in sorted(cells, key=lambda c: c.started)]


def format_schedule(schedule: Sequence[dict]) -> str:
    """One line per worker: its cells in order, busy time, and its wait for the last cell."""
    if not schedule:
        return "no cells"
    end = max(e["end"] for e in schedule)
    lines = []
    for w in sorted({e["worker"] for e in schedule}):
        mine = [e for e in schedule if e["worker"] == w]
        busy = sum(e["end"] - e["start"] for e in mine)
        lines.append(f"worker {w}: " + ", ".join(
            f"{e['cell']} {e['start']:.0f}-{e['end']:.0f} s" for e in mine)
            + f" (busy {busy:.0f} s, idle at the end {end - mine[-1]['end']:.0f} s)")
    return "\n  ".join(lines)


class _CellResult(NamedTuple):
    """One cell's run and score, as a worker sends it back (the floor is applied here)."""

    method: str
    formulation: str
    emd: float
    feasible_fraction: float
    max_violation: float
    gradient_steps: int
    outer_iterations: int
    wall_time: float
    emd_time: float
    status: str
    snapshots: List[np.ndarray]
    inner_test: str
    cpu_time: float           # the process's CPU seconds for the solve and the EMDs
    started: float            # time.time() at the cell's start and end, and the process
    finished: float           # that ran it: the pool's schedule
    worker: int

    def row(self, floor: float) -> Toy2dRow:
        return Toy2dRow(self.method, self.formulation, self.emd, self.emd / floor,
                        self.feasible_fraction, self.max_violation, self.gradient_steps,
                        self.outer_iterations, self.wall_time, self.status,
                        PAPER_EMD.get((self.method, self.formulation)), self.inner_test,
                        self.cpu_time, self.emd_time)


def cell_options(method: str, formulation: str, num_particles: int, alpha: float, seed: int,
                 max_steps: int, record_particles: bool = False, verbose: bool = False,
                 stopping=None) -> SvgdOptions:
    """The options one cell runs with: the method's recipe, with the log barrier started
    from inside the disk and the inner test of :data:`CELL_STOPPING` unless ``stopping``
    is given."""
    if stopping is None:
        stopping = CELL_STOPPING.get(method)
    return SvgdOptions(num_particles=num_particles, alpha=alpha, seed=seed, method=method,
                       formulation=formulation, max_steps=max_steps,
                       start=(InteriorStart(),) if formulation == "log_barrier" else None,
                       stopping=stopping, record_particles=record_particles, verbose=verbose)


def _run_cell(method: str, formulation: str, num_particles: int, alpha: float, seed: int,
              max_steps: int, record_particles: bool, verbose: bool,
              references: Sequence[np.ndarray]) -> _CellResult:
    """Build the program, solve one cell and score it against ``references``.

    With ``verbose`` the solver's progress bar is written as a line every few seconds,
    prefixed by the cell (two workers share one terminal or log)."""
    from ..solver import SvgdSolver
    started, cpu = time.time(), time.process_time()
    problem = make_toy_2d_problem(alpha)
    options = cell_options(method, formulation, num_particles, alpha, seed, max_steps,
                           record_particles, verbose)
    start = time.perf_counter()
    if verbose:
        with contextlib.redirect_stderr(ProgressLines(f"{method}/{formulation}",
                                                      sys.stderr)):
            result = SvgdSolver().Solve(problem.prog, None, options)
    else:
        result = SvgdSolver().Solve(problem.prog, None, options)
    solved = time.perf_counter()
    score = mean_emd(result.particles, references)
    snapshots = [h["particles"] for h in result.history if "particles" in h] + [
        result.particles]
    return _CellResult(method, formulation, score, float(result.feasible.mean()),
                       float(result.violations.max()), int(result.num_gradient_steps),
                       int(result.num_outer_iterations), solved - start,
                       time.perf_counter() - solved, result.status.value, snapshots,
                       _describe_test(result.recipe.stopping),
                       time.process_time() - cpu, started, time.time(), os.getpid())


class ProgressLines(io.TextIOBase):
    """A stream for a progress bar that writes whole lines: the bar's latest state at most
    every ``interval`` seconds and its last one, each after ``label``.

    A bar redraws itself after a carriage return, which a log file keeps as one endless
    line and two processes on one terminal overwrite in turn; text that is not a redraw
    (a warning) passes through unchanged.
    """

    def __init__(self, label: str, stream, interval: float = 5.0):
        super().__init__()
        self.label, self.stream, self.interval = label, stream, float(interval)
        self._last = -np.inf
        self._pending = ""
        self._in_bar = False

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        head, *redraws = text.split("\r")
        if head:
            if self._in_bar and not head.strip():
                self._emit()              # the bar closes: its last state, as one line
            else:
                self.stream.write(head)
            self._in_bar = False
        for redraw in redraws:
            state = redraw.rstrip()
            self._in_bar = bool(state)
            if state:
                self._pending = state
                if redraw.endswith("\n") or time.perf_counter() - self._last >= self.interval:
                    self._emit()
        self.stream.flush()
        return len(text)

    def _emit(self) -> None:
        if self._pending:
            self.stream.write(f"  {self.label}: {self._pending}\n")
            self._last, self._pending = time.perf_counter(), ""


def _describe_test(test) -> str:
    """``"stationarity 0.001"``: a stopping test's name and its threshold."""
    threshold = next((getattr(test, f) for f in ("tolerance", "ratio") if hasattr(test, f)),
                     None)
    return test.name if threshold is None else f"{test.name} {threshold:g}"


_BLAS_LIMIT = []


def _one_blas_thread():
    """BLAS on one thread: the cells' products are small, and one thread per process is
    what the other workers want; it also makes the serial and pooled runs agree bit for
    bit (a threaded BLAS may sum in another order)."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(limits=1, user_api="blas")


#: POT imports every array library it finds for its backends (JAX alone takes seconds on
#: this machine); the EMDs here are on numpy arrays, so a worker skips them.
_POT_BACKENDS_OFF = ("POT_BACKEND_DISABLE_JAX", "POT_BACKEND_DISABLE_PYTORCH",
                     "POT_BACKEND_DISABLE_TENSORFLOW", "POT_BACKEND_DISABLE_CUPY")


def _init_worker() -> None:
    """Pool initializer: pin this worker's BLAS to one thread for its whole life, and let
    its first EMD import POT without the array libraries it does not use."""
    _BLAS_LIMIT.append(_one_blas_thread())
    for key in _POT_BACKENDS_OFF:
        os.environ.setdefault(key, "1")


def format_table(report: Toy2dReport) -> str:
    """Markdown table: our EMD beside the paper's, feasibility, steps, time."""
    lines = [
        f"2D toy, {report.num_particles} particles, alpha = {report.alpha:g}, box [-2, 2]^2 "
        f"(alpha and box: our choice; the paper states neither). Noise floor (EMD between "
        f"independent rejection sets): {report.noise_floor:.3f}",
        "",
        "| method | formulation | EMD | EMD / floor | paper EMD | feasible @1e-6 | max violation "
        "| gradient steps | outer | time [s] | status | inner test |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report.rows:
        paper = f"{r.paper_emd:.3f}" if r.paper_emd is not None else "-"
        lines.append(
            f"| {r.method} | {r.formulation} | {r.emd:.3f} | {r.emd_over_floor:.2f} | {paper} | "
            f"{r.feasible_fraction:.3f} | {r.max_violation:.1e} | {r.gradient_steps} | "
            f"{r.outer_iterations} | {r.wall_time:.1f} | {r.status} | {r.inner_test} |")
    return "\n".join(lines) + "\n"


def plot_toy_2d(report: Toy2dReport, path) -> Path:
    """Paper Fig. 1 style: true density, exp(-alpha f), rejection samples; then each
    method's particles over its outer iterations (up to four snapshots, the last is final)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(report.snapshots)
    ncols = 4
    fig, axes = plt.subplots(1 + len(keys), ncols, figsize=(3 * ncols, 3 * (1 + len(keys))),
                             squeeze=False)
    grid = np.linspace(-2, 2, 201)
    G1, G2 = np.meshgrid(grid, grid)
    expf = np.exp(-report.alpha * (G1 + G2))
    inside = G1 ** 2 + G2 ** 2 <= 2.0
    circle = np.linspace(0, 2 * np.pi, 200)

    def frame(ax, title):
        ax.plot(np.sqrt(2) * np.cos(circle), np.sqrt(2) * np.sin(circle), "k-", lw=0.8)
        ax.set_xlim(-2, 2)
        ax.set_ylim(-2, 2)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=6)

    axes[0, 0].imshow(np.where(inside, expf, 0.0), origin="lower", extent=(-2, 2, -2, 2))
    frame(axes[0, 0], "target p (feasible set only)")
    axes[0, 1].imshow(expf, origin="lower", extent=(-2, 2, -2, 2))
    frame(axes[0, 1], "exp(-alpha f)")
    ref = report.reference
    axes[0, 2].scatter(ref[:, 0], ref[:, 1], s=1, alpha=0.5)
    frame(axes[0, 2], f"rejection samples ({len(ref)})")
    axes[0, 3].axis("off")
    axes[0, 3].text(0, 0.5, f"noise floor EMD {report.noise_floor:.3f}", fontsize=9)
    rows_by_key = {f"{r.method}/{r.formulation}": r for r in report.rows}
    for i, key in enumerate(keys, start=1):
        snaps = report.snapshots[key]
        picks = snapshot_picks(len(snaps), ncols)
        r = rows_by_key[key]
        for j in range(ncols):
            ax = axes[i, j]
            if j >= len(picks):
                ax.axis("off")
                continue
            P = snaps[picks[j]]
            ax.scatter(P[:, 0], P[:, 1], s=1, alpha=0.5)
            last = j == len(picks) - 1
            title = (f"{key} final: EMD {r.emd:.3f}, feas {r.feasible_fraction:.2f}" if last
                     else f"{key} outer {picks[j]}")
            frame(ax, title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=80)
