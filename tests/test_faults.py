"""Faults: what a run survives and how each fault it cannot survive is named.

Each case is a real program (Python costs through pydrake's AutoDiff path), a real process
pool or a real Dask ``LocalCluster``; every pool is shut down by the test that made it. A
fault at one particle (a NaN region) is handled at that particle and never discards the run;
a fault of the machinery (a hung or dead worker, a time budget, Ctrl-C) ends the run with a
named error or a result that says why it ended.
"""
import concurrent.futures
import functools
import hashlib
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd
from pydrake.solvers import MathematicalProgram

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.parallel import WorkerTimeout
from drake_svgd.result import SvgdResult, SvgdStatus
from drake_svgd.stein.finish import Restore


def _values(z) -> np.ndarray:
    return np.array([float(v.value()) if isinstance(v, AutoDiffXd) else float(v) for v in z])


def _in_nan_region(z, every: int) -> bool:
    """True at about 1 in ``every`` inputs: a hash of the input rounded to 1e-3, so the same
    point always gives the same answer and the regions are small squares scattered
    everywhere (a particle meets one at its start, on a trial, or at the end of a move)."""
    digest = hashlib.md5(np.round(_values(z), 3).tobytes()).hexdigest()
    return int(digest[:8], 16) % every == 0


def nan_region_program(every: int = 50):
    """A quadratic cost that is NaN in scattered small regions, on the unit disk."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")

    def cost(z):
        c = (z[0] - 0.3) ** 2 + (z[1] + 0.2) ** 2
        return c * np.nan if _in_nan_region(z, every) else c

    prog.AddCost(cost, vars=x, description="nan_region")
    prog.AddConstraint(lambda z: np.array([z[0] ** 2 + z[1] ** 2]), [-np.inf], [1.0], vars=x,
                       description="disk")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


# --- NaN regions: one particle's fault never discards the run ----------------------------

# Seeds whose runs raised FloatingPointError from the verdict when the restoration could
# move a particle onto a NaN point (4 of 9 runs over seeds 0-4 / 0-3).
@pytest.mark.parametrize("every, seed", [(5, 1), (5, 2), (50, 2)])
def test_a_nan_region_never_discards_the_run(every, seed):
    prog = nan_region_program(every)
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=30, seed=seed))
    # Every particle ends where the program is finite (the restoration refuses NaN points,
    # the re-seeding takes up a particle left on one), so the run keeps all of them.
    assert result.nonfinite_particles.size == 0
    assert np.all(np.isfinite(result.costs))
    assert not any(_in_nan_region(x, every) for x in result.particles)
    assert result.status is SvgdStatus.SUCCESS


def test_a_particle_ending_at_a_nan_is_reported_not_raised():
    # The cost is NaN on plain doubles right of x0 = 0.5, finite on AutoDiff: the run (which
    # evaluates with gradients) never sees it; the verdict (values only) does. Without
    # start or finish parts nothing repairs those particles: the result reports them.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(lambda z: (np.nan if z.dtype != object and z[0] > 0.5 else 0.0)
                 + z[0] ** 2 + z[1] ** 2, vars=x, description="nan_on_doubles")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    options = SvgdOptions(num_particles=20, seed=0, method="Q", start=(), finish=(),
                          max_steps=20)
    result = SvgdSolver().Solve(prog, None, options)
    right = np.flatnonzero(result.particles[:, 0] > 0.5)
    assert right.size > 0
    np.testing.assert_array_equal(result.nonfinite_particles, right)
    assert np.all(np.isnan(result.costs[right])) and np.all(np.isinf(result.violations[right]))
    assert result.particles.shape == (20, 2)
    assert result.status is SvgdStatus.INFEASIBLE_PARTICLES
    assert f"{right.size} particles end at non-finite values" in result.summary()
    assert result.best_index not in right


# --- the time budget -------------------------------------------------------------------------

def slow_program(seconds_per_call: float = 2e-3):
    """A smooth cost that takes ``seconds_per_call`` per particle, on the unit disk."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")

    def cost(z):
        time.sleep(seconds_per_call)
        return (z[0] - 0.3) ** 2 + (z[1] + 0.2) ** 2

    prog.AddCost(cost, vars=x, description="slow")
    prog.AddConstraint(lambda z: np.array([z[0] ** 2 + z[1] ** 2]), [-np.inf], [1.0], vars=x,
                       description="disk")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


def test_the_time_budget_ends_the_run_and_keeps_every_particle():
    # About 20 ms per evaluation of the 10 particles: the default needs several seconds to
    # converge, so a budget of 0.4 s is what ends the SVGD phase; the finish (a restoration)
    # still runs.
    budget = 0.4
    options = SvgdOptions(num_particles=10, seed=0, max_wall_time=budget,
                          finish=(Restore(),))
    started = time.perf_counter()
    result = SvgdSolver().Solve(slow_program(), None, options)
    elapsed = time.perf_counter() - started
    assert result.stop_reason == "max_wall_time"
    assert "the time budget (max_wall_time) ended" in result.message
    assert result.particles.shape == (10, 2) and np.all(np.isfinite(result.particles))
    assert result.num_gradient_steps >= 1
    assert result.restoration["finish"][0]["name"] == "restore"
    # The SVGD phase stopped at the first step past the budget: its last record is within
    # a generous bound of it (one step here is about 0.05 s).
    assert result.history[-1]["wall_time"] < budget + 2.0
    assert elapsed < budget + 10.0


# --- workers: hung, dead, raising, noisy ----------------------------------------------------
#
# Every pool here has one worker process and ``max_workers=2``: of 20 particles, 0-9 go to
# the worker and 10-19 are evaluated in this process (``max_workers=3`` with two workers:
# 0-9 and 10-19 to the workers, 20-29 here). A particle at x0 = 1.9 sits where a fault is;
# the probe points that check a worker's program stay below x0 = 1.6.

def _start(n: int = 20, faulty=(3,)):
    X0 = np.random.default_rng(0).uniform(-1, 1, (n, 2))
    X0[list(faulty)] = [1.9, 0.0]
    return X0


def faulty_program(fault: str = "none", main_pid: int = 0, marker: str = ""):
    """x0² + x1² on the box [-2, 2]², with a fault right of x0 = 1.7, away from ``main_pid``
    (the calling process, so only a worker meets it): "hang" sleeps (an alarm interrupts
    the sleep), "hard_hang" sleeps with the alarm signal blocked (as compiled code that
    never returns to Python), "die" ends the worker process (once, where ``marker`` names a
    file that does not exist yet), "raise" raises (in any process)."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")

    def cost(z):
        here = os.getpid() == main_pid
        if _values(z)[0] > 1.7:
            if fault == "raise":
                raise ValueError("bad region")
            if fault == "hang" and not here:
                time.sleep(60.0)
            if fault == "hard_hang" and not here:
                signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
                time.sleep(60.0)
            if fault == "die" and not here and not (marker and os.path.exists(marker)):
                if marker:
                    pathlib.Path(marker).touch()
                os._exit(3)
        return z[0] ** 2 + z[1] ** 2

    prog.AddCost(cost, vars=x, description="faulty")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


def _solver(executor, fault, max_workers=2, **kwargs):
    factory = functools.partial(faulty_program, fault, os.getpid())
    return SvgdSolver(executor=executor, program_factory=factory, max_workers=max_workers,
                      **kwargs), factory()


QUICK = SvgdOptions(max_steps=5, seed=0)


def _dead(pid: int) -> bool:
    try:
        status = pathlib.Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in status


def test_a_hung_worker_is_interrupted_naming_the_binding_and_the_pool_lives_on():
    with ProcessPoolExecutor(1) as pool:
        solver, prog = _solver(pool, "hang", worker_timeout=2)
        with pytest.raises(WorkerTimeout, match=r"binding PyFunctionCost\[0\] 'faulty' did not "
                                                r"return within 2 s at particles 0-9 \(worker "
                                                r"pid \d+\); it was interrupted there"):
            solver.Solve(prog, _start(), QUICK)
        # Interrupted in its binding, the worker is free for the next job.
        assert pool.submit(int, 7).result(timeout=10) == 7


def test_a_worker_hung_beyond_interruption_is_abandoned_and_the_pool_closes():
    pool = ProcessPoolExecutor(1)
    try:
        solver, prog = _solver(pool, "hard_hang", worker_timeout=2)
        with pytest.raises(WorkerTimeout, match=r"a worker of the process pool \(pids \[\d+\]\) "
                                                r"did not answer within 2 s .* evaluating "
                                                r"PyFunctionCost\[0\] 'faulty' at particles "
                                                r"0-9; the run is ended\. The pool's processes "
                                                r"were ended"):
            solver.Solve(prog, _start(), QUICK)
        pids = list(pool._processes or ())
    finally:
        began = time.perf_counter()
        pool.shutdown(wait=True)
    assert time.perf_counter() - began < 30.0       # closable: nothing left to join
    assert all(_dead(pid) for pid in pids)


def test_a_dead_pool_worker_is_named_with_what_it_evaluated():
    pool = ProcessPoolExecutor(1)
    try:
        solver, prog = _solver(pool, "die")
        with pytest.raises(concurrent.futures.process.BrokenProcessPool,
                           match=r"a worker process of the pool died while evaluating "
                                 r"PyFunctionCost\[0\] 'faulty' at particles 0-9 .*shut it "
                                 r"down and make a new one"):
            solver.Solve(prog, _start(), QUICK)
    finally:
        pool.shutdown(wait=True)


def test_an_error_in_a_chunk_names_the_global_particle_index():
    # Particle 13 is the worker's 4th of its chunk 10-19; particle 23 is this process's.
    with ProcessPoolExecutor(2) as pool:
        for faulty, where in ((13, r"in worker pid \d+, particles 10-19"),
                              (23, r"in this process, particles 20-29")):
            solver, prog = _solver(pool, "raise", max_workers=3)
            with pytest.raises(ValueError, match=rf"binding PyFunctionCost\[0\] 'faulty' "
                                                 rf"\(generic path\) raised at particle "
                                                 rf"{faulty}: ValueError: bad region \({where}\)"):
                solver.Solve(prog, _start(30, (faulty,)), QUICK)


def noisy_program():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    noise = np.random.default_rng()
    prog.AddCost(lambda z: z[0] ** 2 + z[1] ** 2 + 0.01 * noise.standard_normal(), vars=x,
                 description="noisy")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


def test_a_noisy_cost_with_an_executor_is_refused_saying_what_differs():
    with ProcessPoolExecutor(1) as pool:
        solver = SvgdSolver(executor=pool, program_factory=noisy_program, max_workers=2)
        with pytest.raises(ValueError, match=r"the program is not deterministic, so .*the program "
                                             r"itself, not the factory, differs .*cost binding "
                                             r"PyFunctionCost\[0\] 'noisy' values differ at "
                                             r"probe point 0") as raised:
            solver.Solve(noisy_program(), None, QUICK)
    assert "does not match" not in str(raised.value)


@pytest.mark.parametrize("timeout", [0, -1.0, float("inf"), "2", True])
def test_a_bad_worker_timeout_raises(timeout):
    with ProcessPoolExecutor(1) as pool:
        with pytest.raises(ValueError, match=r"`worker_timeout` must be a positive finite "
                                             r"number of seconds or None"):
            SvgdSolver(executor=pool, program_factory=noisy_program, worker_timeout=timeout)
    with pytest.raises(ValueError, match=r"`worker_timeout` is only used with `executor`"):
        SvgdSolver(worker_timeout=5.0)


_CTRL_C_SCRIPT = """
import os, sys, time
import numpy as np
from concurrent.futures import ProcessPoolExecutor
from pydrake.autodiffutils import AutoDiffXd
from pydrake.solvers import MathematicalProgram
from drake_svgd import SvgdOptions, SvgdSolver

MARKER, MAIN = sys.argv[1], os.getpid()


def program():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")

    def cost(z):
        x0 = z[0].value() if isinstance(z[0], AutoDiffXd) else float(z[0])
        if x0 > 1.7 and os.getpid() != MAIN:
            with open(MARKER, "w") as f:
                f.write(str(os.getpid()))
            time.sleep(3600)
        return z[0] ** 2 + z[1] ** 2

    prog.AddCost(cost, vars=x)
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


def solve(executor):
    X0 = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    X0[3] = [1.9, 0.0]
    SvgdSolver(executor=executor, program_factory=program, max_workers=2).Solve(
        program(), X0, SvgdOptions(max_steps=5))


if __name__ == "__main__":
    if sys.argv[2] == "pool":
        with ProcessPoolExecutor(1) as pool:
            solve(pool)
    else:
        import distributed
        with distributed.LocalCluster(processes=True, n_workers=1, threads_per_worker=1,
                                      dashboard_address=":0") as cluster, \
                distributed.Client(cluster) as client:
            solve(client.get_executor())
"""


@pytest.mark.parametrize("executor", ["pool", "dask"])
def test_ctrl_c_with_a_hung_worker_lets_the_interpreter_exit(tmp_path, executor):
    # A worker sleeps for an hour (no worker_timeout: the default waits 60 s); Ctrl-C in
    # the caller must end the run and the interpreter, which joins a pool's workers (and
    # closes a Dask cluster whose worker is busy).
    if executor == "dask":
        pytest.importorskip("distributed")
    script, marker = tmp_path / "hung.py", tmp_path / "worker_pid"
    script.write_text(textwrap.dedent(_CTRL_C_SCRIPT))
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).parents[1]))
    child = subprocess.Popen([sys.executable, str(script), str(marker), executor], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while not marker.exists() or not marker.read_text():
            assert child.poll() is None and time.monotonic() < deadline, child.stderr.read()
            time.sleep(0.1)
        worker = int(marker.read_text())
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=30.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode != 0 and "KeyboardInterrupt" in err
    assert _dead(worker)


# --- a redrawn objective (before_step) reaches the workers ----------------------------------

_REDRAWN: dict = {}


class Redrawer:
    """A before_step with state: each step draws a new cost scale from its own generator
    (so a worker must call it for every step, in order, from the caller's start state)."""

    def __init__(self, key: str, seed: int = 7):
        self.key, self.rng = key, np.random.default_rng(seed)

    def __call__(self, step: int) -> None:
        _REDRAWN[self.key] = 1.0 + float(self.rng.uniform(0.0, 3.0))


def redrawn_program(key: str, state: dict = _REDRAWN):
    """A cost whose scale ``state[key]`` a before_step redraws (1 before the first redraw)."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(lambda z: state.get(key, 1.0) * ((z[0] - 0.5) ** 2 + z[1] ** 2), vars=x,
                 description="redrawn")
    prog.AddBoundingBoxConstraint(-2, 2, x)
    return prog


def _redrawn_runs(executor):
    """The same redrawn run serially and over ``executor`` (fresh state keys for each)."""
    results = []
    for ex in (None, executor):
        key = uuid.uuid4().hex
        options = SvgdOptions(num_particles=20, max_steps=30, seed=0, step_rule="adam",
                              before_step=Redrawer(key))
        solver = (SvgdSolver() if ex is None else SvgdSolver(
            executor=ex, program_factory=functools.partial(redrawn_program, key),
            max_workers=2))
        results.append(solver.Solve(redrawn_program(key), None, options))
    return results


def test_before_step_reaches_the_pool_workers_bit_for_bit():
    with ProcessPoolExecutor(1) as pool:
        serial, parallel = _redrawn_runs(pool)
    np.testing.assert_array_equal(parallel.particles, serial.particles)
    assert parallel.num_gradient_steps == serial.num_gradient_steps == 30


def test_a_before_step_that_cannot_reach_the_workers_is_refused_by_name():
    key = uuid.uuid4().hex
    with ProcessPoolExecutor(1) as pool:
        factory = functools.partial(redrawn_program, key)
        solver = SvgdSolver(executor=pool, program_factory=factory, max_workers=2)
        with pytest.raises(TypeError, match=r"`before_step` must be picklable to reach the "
                                            r"executor's workers"):
            solver.Solve(factory(), None, QUICK.replace(before_step=lambda step: None))
        # A redraw of state that only this process's program reads (its own dict): the
        # workers' copy of the hook changes their copy of the dict, which their program
        # does not read. The probe check sees it after the first redraw.
        own = {}
        mine = functools.partial(redrawn_program, key, own)
        with pytest.raises(ValueError, match=r"`before_step` does not reach the workers: after "
                                             r"the redraw of step 0, binding "
                                             r"PyFunctionCost\[0\] 'redrawn' gives"):
            SvgdSolver(executor=pool, program_factory=mine, max_workers=2).Solve(
                mine(), None, QUICK.replace(before_step=functools.partial(_set_scale, own,
                                                                          key)))


def _set_scale(state: dict, key: str, step: int) -> None:
    state[key] = 2.0 + step


# --- NaN regions, budgets and results over a process pool ---------------------------------

def test_a_nan_region_over_a_pool_gives_the_serial_run():
    prog = nan_region_program(5)
    options = SvgdOptions(num_particles=30, seed=1, max_steps=40)
    serial = SvgdSolver().Solve(prog, None, options)
    with ProcessPoolExecutor(1) as pool:
        parallel = SvgdSolver(executor=pool, program_factory=functools.partial(
            nan_region_program, 5), max_workers=2).Solve(nan_region_program(5), None, options)
    np.testing.assert_array_equal(parallel.particles, serial.particles)
    assert parallel.nonfinite_particles.size == 0


def test_the_time_budget_over_a_pool():
    with ProcessPoolExecutor(1) as pool:
        solver = SvgdSolver(executor=pool, program_factory=slow_program, max_workers=2)
        result = solver.Solve(slow_program(), None, SvgdOptions(
            num_particles=10, seed=0, max_wall_time=0.4, finish=(Restore(),)))
    assert result.stop_reason == "max_wall_time" and result.particles.shape == (10, 2)


def solve_here(seed: int = 0) -> SvgdResult:
    """A run made in whatever process calls it (a pool worker, a Dask worker)."""
    return SvgdSolver().Solve(faulty_program(), None, SvgdOptions(num_particles=8, seed=seed,
                                                                  max_steps=10))


def _check_returned(remote: SvgdResult) -> None:
    local = solve_here()
    np.testing.assert_array_equal(remote.particles, local.particles)
    assert remote.status is local.status
    # Its variables are found by name: a program built the same way here has others.
    prog = faulty_program()
    x = prog.decision_variables()
    np.testing.assert_array_equal(remote.GetParticles(x), local.GetParticles(
        local.decision_variables))
    assert remote.ToMathematicalProgramResult(prog).num_suboptimal_solution() == 8
    with pytest.raises(ValueError, match="built without its problem"):
        remote.trust()


def test_a_result_returns_from_a_pool_worker():
    with ProcessPoolExecutor(1) as pool:
        remote = pool.submit(solve_here).result(timeout=120)
    _check_returned(remote)


# --- Dask: a real LocalCluster --------------------------------------------------------------

def _cluster(**config):
    distributed = pytest.importorskip("distributed")
    import dask
    with dask.config.set(config):
        cluster = distributed.LocalCluster(processes=True, n_workers=1, threads_per_worker=1,
                                           dashboard_address=":0")
    return distributed, cluster


@pytest.fixture(scope="module")
def dask_executor():
    distributed, cluster = _cluster()
    with cluster, distributed.Client(cluster) as client:
        yield client.get_executor()


def test_before_step_reaches_the_dask_workers_bit_for_bit(dask_executor):
    serial, parallel = _redrawn_runs(dask_executor)
    np.testing.assert_array_equal(parallel.particles, serial.particles)


def test_nan_regions_budgets_and_results_over_dask(dask_executor):
    options = SvgdOptions(num_particles=30, seed=2, max_steps=40)
    serial = SvgdSolver().Solve(nan_region_program(50), None, options)
    parallel = SvgdSolver(executor=dask_executor, program_factory=functools.partial(
        nan_region_program, 50), max_workers=2).Solve(nan_region_program(50), None, options)
    np.testing.assert_array_equal(parallel.particles, serial.particles)
    budgeted = SvgdSolver(executor=dask_executor, program_factory=slow_program,
                          max_workers=2).Solve(slow_program(), None, SvgdOptions(
                              num_particles=10, seed=0, max_wall_time=0.4,
                              finish=(Restore(),)))
    assert budgeted.stop_reason == "max_wall_time"
    _check_returned(dask_executor.submit(solve_here).result(timeout=120))


def test_a_hung_dask_worker_is_named_and_the_cluster_closes():
    distributed, cluster = _cluster()
    with cluster, distributed.Client(cluster) as client:
        solver, prog = _solver(client.get_executor(), "hang", worker_timeout=2)
        with pytest.raises(WorkerTimeout, match=r"Dask worker tcp://[\d.:]+ did not answer "
                                                r"within 2 s .* evaluating PyFunctionCost\[0\] "
                                                r"'faulty' at particles 0-9"):
            solver.Solve(prog, _start(), QUICK)
        began = time.perf_counter()
    assert time.perf_counter() - began < 30.0       # the busy worker does not hold it open


@pytest.fixture(scope="module")
def dying_executor():
    """A cluster that retries a task once after its worker died (then KilledWorker)."""
    distributed, cluster = _cluster(**{"distributed.scheduler.allowed-failures": 1})
    with cluster, distributed.Client(cluster) as client:
        yield distributed, client.get_executor()


def test_a_dask_worker_that_dies_once_is_retried_bit_for_bit(dying_executor, tmp_path):
    _, executor = dying_executor
    serial = SvgdSolver().Solve(faulty_program(), _start(), QUICK)
    factory = functools.partial(faulty_program, "die", os.getpid(), str(tmp_path / "died"))
    result = SvgdSolver(executor=executor, program_factory=factory, max_workers=2).Solve(
        factory(), _start(), QUICK)
    assert (tmp_path / "died").exists()             # a worker did die
    np.testing.assert_array_equal(result.particles, serial.particles)


def test_a_dask_worker_that_always_dies_is_a_clear_killed_worker(dying_executor):
    distributed, executor = dying_executor
    solver, prog = _solver(executor, "die")
    with pytest.raises(distributed.KilledWorker, match=r"_evaluate_chunk.*died"):
        solver.Solve(prog, _start(), QUICK)


# --- process state ----------------------------------------------------------------------

_THREADS_SCRIPT = """
import concurrent.futures, json
import numpy as np
from threadpoolctl import threadpool_info
from pydrake.solvers import MathematicalProgram
from drake_svgd import SvgdOptions, SvgdSolver


def blas():
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def program(d=10):
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(d, "x")
    prog.AddQuadraticCost(np.eye(d), np.zeros(d), x)
    return prog


def fails_at_step_5(step):
    if step == 5:
        raise RuntimeError("redraw failed")


before = blas()
runs = [SvgdOptions(num_particles=400, seed=0, max_steps=40),
        SvgdOptions(num_particles=400, seed=1, max_steps=40, step_rule="adam",
                    before_step=fails_at_step_5)]
with concurrent.futures.ThreadPoolExecutor(2) as threads:
    futures = [threads.submit(SvgdSolver().Solve, program(), None, o) for o in runs]
    ok = futures[0].result().particles.shape == (400, 10)
    failed = type(futures[1].exception()).__name__
print(json.dumps({"before": before, "after": blas(), "ok": ok, "failed": failed}))
"""


def test_two_solves_in_two_threads_leave_the_blas_threads_as_they_were(tmp_path):
    # In a fresh interpreter (BLAS at its own default): 400 particles in d = 10, so the
    # kernel's tiles run with BLAS limited to one thread; one run finishes, the other
    # raises mid-run, their limits interleave. The process keeps its BLAS threads.
    import json
    pytest.importorskip("threadpoolctl")
    script = tmp_path / "threads.py"
    script.write_text(_THREADS_SCRIPT)
    # A Dask LocalCluster sets these in its caller's environment (for its workers) and
    # leaves them: without them BLAS takes its own default.
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    env["PYTHONPATH"] = str(pathlib.Path(__file__).parents[1])
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["ok"] and report["failed"] == "RuntimeError"
    if max(report["before"], default=1) < 2:
        pytest.skip("BLAS runs on one thread here: there is no limit to restore")
    assert report["after"] == report["before"]
