"""SvgdOptions: every setting of a run, validated once, readable from pydrake SolverOptions."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping, Optional, Union

__all__ = ["SvgdOptions", "SOLVER_NAME", "METHODS"]

SOLVER_NAME = "SVGD"

#: ``"Q"`` and ``"p"`` are the paper's Algorithms 1 and 2. ``"hybrid"`` runs the p method
#: (accurate distribution, shared parameters) and then restores exact feasibility of the
#: few particles left just outside by per-particle Gauss-Newton steps (``stein.restoration``).
METHODS = ("hybrid", "Q", "p")
KERNELS = ("rbf", "independent")
BOX_CHOICES = ("project", "tanh", "sigmoid", "sin", "inequalities")


def _frozen(mapping: Optional[Mapping]) -> Mapping:
    return MappingProxyType(dict(mapping or {}))


@dataclass(frozen=True)
class SvgdOptions:
    """Options of :meth:`drake_svgd.SvgdSolver.Solve`.

    Parameters
    ----------
    num_particles : int
        Number of particles n (ignored when ``initial_guess`` is an (n, d) array).
    alpha : float
        Inverse temperature of the target p(x) ∝ exp(-alpha f(x)) on the feasible set.
    seed : int or None
        Seed of the ``numpy.random.Generator`` that draws initial particles.
    method : {"hybrid", "Q", "p"}
    formulation : str or object
        ``"augmented_lagrangian"``, ``"quadratic_penalty"``, ``"log_barrier"``,
        ``"relaxed_log_barrier"``, or an object with the formulation protocol.
    formulation_parameters : mapping
        Keyword arguments of the formulation (e.g. ``initial_penalty``, ``penalty_growth``).
    kernel : {"rbf", "independent"} or a kernel object (``kernel(X) -> KernelEvaluation``).
    bandwidth_factor : float
        Multiplies the median-heuristic bandwidth of the RBF kernel.
    step_rule : {"line_search", "fixed", "adam"} or a step-rule object.
    step_parameters : mapping
        Keyword arguments of the step rule.
    box : {"project", "tanh", "sigmoid", "sin", "inequalities"} or None
        Box-bound handling; None picks ``"project"`` for Q, ``"tanh"`` for p and
        ``"inequalities"`` for hybrid (its restoration then treats bounds like any row; a
        tanh map saturates where a strong cost pushes particles to a face, and they stay).
    include_log_det : bool
        Include log|det m'(x)| of a box map so the density is right in the unbounded space.
    pooling : {"min", "max", "mean"}
        How the p method pools per-particle multiplier updates into shared ones.
    tolerance : float
        Max constraint violation (equalities, inequalities, box) for a particle to count as
        feasible.
    max_steps, max_outer_iterations, inner_max_steps : int
        Budgets of gradient steps in total, outer iterations, steps per inner loop.
    inner_tolerance : float
        Inner loop stops when a step's RMS displacement is below this times the particles'
        RMS spread.
    initial_std : float
        Standard deviation of the initial Gaussian draw in unbounded coordinates.
    hybrid_max_penalty : float
        Cap on the hybrid method's penalty weights, relative to ``alpha`` (the cap is
        ``hybrid_max_penalty * alpha`` unless ``formulation_parameters`` sets
        ``max_penalty``): the violation left at the cap scales with alpha / penalty. The p phase stops once the penalty is at the cap and its inner loop
        has converged. A moderate cap keeps the stiffness that sets the one shared step size
        small, so the particles keep moving; the few left just outside (about 1/sqrt(cap)
        away) are then restored. Measured on the 2D example: cap 100 gave EMD 0.94x the noise
        floor, while letting the penalty grow to 1e6 froze the step at 1e-7 and ended at 2x.
    hybrid_tolerance : float
        The hybrid method's p phase ends once every particle violates by at most this (and
        its inner loop converged); restoration then brings each particle to ``tolerance``.
        A moderate value keeps the shared penalty, and so the stiffness that sets the one
        shared step size, small: the particles it leaves outside are this close to the
        boundary, so moving them onto it changes the distribution by a negligible amount.
    restore_infeasible : bool
        Q and p: after the run, move the particles still violating by more than
        ``tolerance`` onto the feasible set by per-particle Gauss-Newton steps (the hybrid's
        finish, ``stein.restoration``; feasible particles are not moved). The hybrid always
        does this (it is the method's last phase), whatever this flag says. The number
        restored is ``result.restoration["num_restored"]``; the status is judged after it.
    feasibility_phase : bool
        For barriers: move infeasible initial particles strictly inside first (otherwise a
        log barrier with an infeasible start raises).
    preconditioner : (d, d) array or None
        A constant symmetric positive definite matrix P: the kernel becomes the matrix-valued
        k(x, y) P, so every particle moves along P times its Stein direction. The target is
        unchanged; a P close to the inverse Hessian of a badly conditioned cost (e.g. a
        trajectory's acceleration cost) removes the crawl of plain gradient steps.
    cost_hessian : (d, d) array or None
        Hessian of a cost with a constant one (e.g. a trajectory's acceleration cost): each
        particle then moves along A_i^-1 times its direction, A_i = alpha C + J_i^T L'' J_i
        (Gauss-Newton metric of its potential), so a grown penalty costs no extra steps.
        Replaces ``preconditioner``; the fixed points are unchanged.
    stationarity_tolerance : float or None
        If set, the inner loop converges when the mean over particles of phi_i . r_i (the
        squared Newton decrement with ``cost_hessian``) stays below it, instead of the
        displacement test of ``inner_tolerance``.
    before_step : callable or None
        Called as ``before_step(step_index)`` before every gradient step, e.g. to draw a new
        point subset of a stochastic objective (Stein ICP); the particles are re-evaluated
        after it. Pair it with ``step_rule="adam"`` or ``"fixed"``: a line search on an
        objective that changes every step compares different functions.
    executor : concurrent.futures.Executor or None
        Evaluate the per-particle (AutoDiff / Python-function) bindings in parallel: the
        particles are split in chunks over ``executor.submit`` (a ``ProcessPoolExecutor``,
        or ``distributed.Client(...).get_executor()`` for a Dask cluster). The caller owns
        (and shuts down) the executor. Same seed, same particles as the serial run.
    program_factory : callable or None
        Required with ``executor``: a picklable callable (module-level function or a
        ``functools.partial`` of one) that builds the same ``MathematicalProgram`` (or an
        object with a ``prog`` attribute) in each worker, because a program cannot be
        pickled. Checked against the solved program (variables, bindings, order).
    max_workers : int, pydrake.common.Parallelism or None
        The governor: at most this many processes evaluate at once, this one included (it
        takes one chunk while the executor runs ``max_workers - 1``). Default: the
        executor's worker count plus one, else ``os.cpu_count()``.
    record_particles : bool
        Keep a copy of the particles in each history entry (for figures).
    verbose : bool
        Show a progress bar.
    """

    num_particles: int = 100
    alpha: float = 1.0
    seed: Optional[int] = 0
    method: str = "hybrid"
    formulation: Any = "augmented_lagrangian"
    formulation_parameters: Mapping = field(default_factory=dict)
    kernel: Any = "rbf"
    bandwidth_factor: float = 1.0
    step_rule: Any = "line_search"
    step_parameters: Mapping = field(default_factory=dict)
    box: Optional[str] = None
    include_log_det: bool = True
    pooling: str = "min"
    tolerance: float = 1e-6
    max_steps: int = 5000
    max_outer_iterations: int = 50
    inner_max_steps: int = 200
    inner_tolerance: float = 1e-4
    initial_std: float = 1.0
    hybrid_max_penalty: float = 100.0
    hybrid_tolerance: float = 1e-2
    restore_infeasible: bool = False
    feasibility_phase: bool = False
    preconditioner: Any = None
    cost_hessian: Any = None
    stationarity_tolerance: Optional[float] = None
    before_step: Any = None
    executor: Any = None
    program_factory: Any = None
    max_workers: Optional[int] = None
    record_particles: bool = False
    verbose: bool = False

    def __post_init__(self):
        object.__setattr__(self, "formulation_parameters", _frozen(self.formulation_parameters))
        object.__setattr__(self, "step_parameters", _frozen(self.step_parameters))
        if not (isinstance(self.num_particles, int) and self.num_particles >= 1):
            raise ValueError(f"`num_particles` must be a positive int, got {self.num_particles!r}")
        for name in ("alpha", "tolerance", "inner_tolerance", "initial_std", "bandwidth_factor",
                     "hybrid_tolerance", "hybrid_max_penalty"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and value < float("inf")):
                raise ValueError(f"`{name}` must be a positive finite number, got {value!r}")
        for name in ("max_steps", "max_outer_iterations", "inner_max_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"`{name}` must be a positive int, got {value!r}")
        if not isinstance(self.restore_infeasible, bool):
            raise ValueError(f"`restore_infeasible` must be True or False, got "
                             f"{self.restore_infeasible!r}")
        if self.method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}, got {self.method!r}")
        if isinstance(self.kernel, str) and self.kernel not in KERNELS:
            raise ValueError(f"`kernel` must be one of {KERNELS} or a kernel object, "
                             f"got {self.kernel!r}")
        if self.box is not None and self.box not in BOX_CHOICES:
            raise ValueError(f"`box` must be one of {BOX_CHOICES} or None, got {self.box!r}")
        if self.method == "Q" and self.box not in (None, "project"):
            raise ValueError(f"the Q method handles the box by projection; `box`={self.box!r} "
                             "is for the p method")
        if self.pooling not in ("min", "max", "mean"):
            raise ValueError(f"`pooling` must be 'min', 'max' or 'mean', got {self.pooling!r}")
        if self.executor is not None and not callable(getattr(self.executor, "submit", None)):
            raise ValueError(f"`executor` must be a concurrent.futures.Executor (with "
                             f"submit()), got {type(self.executor).__name__}")
        if self.executor is not None and self.program_factory is None:
            raise ValueError("`executor` needs `program_factory`: a MathematicalProgram cannot "
                             "be pickled, so each worker builds its own copy from a picklable "
                             "callable that returns it")
        if self.program_factory is not None and not callable(self.program_factory):
            raise ValueError(f"`program_factory` must be callable, got "
                             f"{type(self.program_factory).__name__}")
        if self.program_factory is not None and self.executor is None:
            raise ValueError("`program_factory` is only used with `executor`; pass an executor "
                             "or drop the factory")
        if callable(getattr(self.max_workers, "num_threads", None)):
            # pydrake.common.Parallelism, Drake's own governor: take its thread count.
            object.__setattr__(self, "max_workers", int(self.max_workers.num_threads()))
        if self.max_workers is not None and not (
                isinstance(self.max_workers, int) and self.max_workers >= 1):
            raise ValueError(f"`max_workers` must be a positive int or None, got "
                             f"{self.max_workers!r}")
        if self.seed is not None and not isinstance(self.seed, int):
            raise ValueError(f"`seed` must be an int or None, got {self.seed!r}")

    @property
    def resolved_box(self) -> str:
        if self.box is not None:
            return self.box
        return {"Q": "project", "hybrid": "inequalities"}.get(self.method, "tanh")

    @property
    def restores(self) -> bool:
        """Whether the run ends with the Gauss-Newton restoration (always for the hybrid)."""
        return self.method == "hybrid" or self.restore_infeasible

    def replace(self, **changes) -> "SvgdOptions":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_solver_options(cls, solver_options, solver_id=None) -> "SvgdOptions":
        """Read the options keyed by ``SvgdSolver.id()`` from a pydrake ``SolverOptions``.

        Only scalar fields can travel this way (SolverOptions holds int, float and str);
        unknown option names raise rather than being silently ignored.
        """
        name = SOLVER_NAME if solver_id is None else solver_id.name()
        given = dict(solver_options.options.get(name, {}))
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(given) - set(fields))
        if unknown:
            raise ValueError(f"unknown SVGD option(s) {unknown} in SolverOptions; known: "
                             f"{sorted(fields)}")
        kwargs = {}
        for key, value in given.items():
            default = fields[key].default
            if isinstance(default, bool):
                value = bool(value)
            elif isinstance(default, float) and isinstance(value, int):
                value = float(value)
            kwargs[key] = value
        return cls(**kwargs)
