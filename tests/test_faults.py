"""Faults: what a run survives and how each fault it cannot survive is named.

Each case is a real program (Python costs through pydrake's AutoDiff path), a real process
pool or a real Dask ``LocalCluster``; every pool is shut down by the test that made it. A
fault at one particle (a NaN region) is handled at that particle and never discards the run;
a fault of the machinery (a hung or dead worker, a time budget, Ctrl-C) ends the run with a
named error or a result that says why it ended.
"""
import hashlib
import time

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd
from pydrake.solvers import MathematicalProgram

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.result import SvgdStatus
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
