"""SvgdOptions: the settings of a run, validated once, readable from pydrake SolverOptions.

A run is a recipe (``method``: a name in ``stein.methods.RECIPES`` or a ``Recipe``) plus the
user's size, temperature and seed. The part fields (``formulation``, ``kernel``,
``step_rule``, ``preconditioner``, ``stopping``, ``start``, ``finish``) and the step budget
default to None, meaning "the recipe's"; a value given here replaces the recipe's (each a
configured object, or a name). The rest of a recipe (its box, its budgets) changes through
``method=RECIPES[name].replace(...)``; how the program is evaluated (an executor) is the
solver object's (``SvgdSolver(executor=...)``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

__all__ = ["SvgdOptions", "SOLVER_NAME", "METHODS", "REMOVED_FIELDS"]

SOLVER_NAME = "SVGD"

#: The named recipes (``stein.methods.RECIPES``); "Q" and "p" are the paper's Algorithms 1
#: and 2.
METHODS = ("hybrid", "Q", "p")
KERNELS = ("rbf", "independent")

#: Fields that hold objects (parts, callables): not representable in pydrake SolverOptions.
OBJECT_FIELDS = ("start", "finish", "preconditioner", "stopping", "before_step")

#: Fields of earlier versions and what replaces each.
REMOVED_FIELDS = {
    "formulation_parameters": "a configured object, e.g. "
                              "formulation=AugmentedLagrangian(initial_penalty=10.0)",
    "step_parameters": "a configured object, e.g. step_rule=Adam(step_size=1e-2)",
    "bandwidth_factor": "kernel=RBFKernel(bandwidth_factor=...)",
    "include_log_det": "method=RECIPES['p'].replace(box=Tanh(include_log_det=...))",
    "pooling": "formulation=AugmentedLagrangian(pooling=...)",
    "inner_max_steps": "method=RECIPES[name].replace(budget=Budget(inner_max_steps=...))",
    "max_outer_iterations": "method=RECIPES[name].replace(budget=Budget("
                            "max_outer_iterations=...)) (the outer loop's length belongs to "
                            "the recipe's penalty schedule; the run's budget is `max_steps`)",
    "inner_tolerance": "stopping=DisplacementTest(tolerance=...)",
    "hybrid_max_penalty": "formulation=AugmentedLagrangian(max_penalty=PerAlpha(...))",
    "hybrid_tolerance": "stopping=StationarityTest(phase_tolerance=...)",
    "box": "method=RECIPES[name].replace(box=...) (how bounds are kept is the method's)",
    "initial_std": "initial_guess=<an (n, d) array of initial particles>",
    "restore_infeasible": "finish=(Restore(),)",
    "feasibility_phase": "start=(InteriorStart(),)",
    "cost_hessian": "preconditioner=GaussNewton(cost_hessian)",
    "stationarity_tolerance": "stopping=StationarityTest(tolerance=...)",
    "executor": "SvgdSolver(executor=..., program_factory=...) (how the program is "
                "evaluated is the solver's, not the algorithm's)",
    "program_factory": "SvgdSolver(executor=..., program_factory=...)",
    "max_workers": "SvgdSolver(executor=..., program_factory=..., max_workers=...)",
}


@dataclass(frozen=True, init=False)
class SvgdOptions:
    """Options of :meth:`drake_svgd.SvgdSolver.Solve`.

    Parameters
    ----------
    num_particles : int
        Number of particles n (ignored when ``initial_guess`` is an (n, d) array).
    alpha : float
        Inverse temperature of the target p(x) ∝ exp(-alpha f(x)) on the feasible set.
    seed : int or None
        Seed of the ``numpy.random.Generator`` of the run (initial draw, re-seeding).
    method : str or Recipe
        A name in ``RECIPES`` (``"hybrid"``, ``"Q"``, ``"p"``, the presets) or a ``Recipe``.
    formulation : str or object, optional
        ``"augmented_lagrangian"``, ``"quadratic_penalty"``, ``"log_barrier"``,
        ``"relaxed_log_barrier"``, or a configured formulation object.
    kernel : {"rbf", "independent"} or a kernel object (``kernel(X) -> KernelEvaluation``).
    step_rule : {"line_search", "per_particle_line_search", "fixed", "adam"} or an object.
    preconditioner : object or (d, d) array, optional
        ``GaussNewton(cost_hessian)``, ``ConstantMetric(P)`` or a constant SPD matrix P.
    stopping : object, optional
        The inner-loop test: ``StationarityTest(tolerance)``, ``DisplacementTest(tolerance)``.
    start, finish : tuple of parts, optional
        Moves before / after SVGD (``stein.finish``: ``Restore()``, ``Reseed()``,
        ``Project(fn)``, ``InteriorStart()``); they never move a feasible particle.
    tolerance : float
        Max violation (equalities, inequalities, box) for a particle to count as feasible.
    max_steps : int, optional
        The budget of gradient steps in total.
    before_step : callable, optional
        ``before_step(step_index)`` before every gradient step, to redraw a stochastic
        objective (e.g. a point subset); pair it with ``step_rule="adam"`` or ``"fixed"``.
    max_wall_time : float, optional
        Seconds from the start of ``Solve``: the SVGD phase stops at the first step after
        it, the finish parts still run (restoring what is near the set), and the result
        keeps every particle, with ``stop_reason="max_wall_time"``.
    record_particles : bool
        Keep a copy of the particles in each history entry (for figures).
    verbose : bool
        Show a progress bar.
    """

    num_particles: int = 100
    alpha: float = 1.0
    seed: Optional[int] = 0
    method: Any = "hybrid"
    formulation: Any = None
    kernel: Any = None
    step_rule: Any = None
    preconditioner: Any = None
    stopping: Any = None
    start: Any = None
    finish: Any = None
    tolerance: float = 1e-6
    max_steps: Optional[int] = None
    before_step: Any = None
    max_wall_time: Optional[float] = None
    record_particles: bool = False
    verbose: bool = False

    def __init__(self, **kwargs):
        fields = {f.name: f for f in dataclasses.fields(self)}
        for name in kwargs:
            if name in REMOVED_FIELDS:
                raise TypeError(f"SvgdOptions has no field `{name}` any more; use "
                                f"{REMOVED_FIELDS[name]}")
            if name not in fields:
                raise TypeError(f"SvgdOptions got an unknown field `{name}`"
                                f"{_time_hint([name])}; known: {sorted(fields)}")
        for name, f in fields.items():
            object.__setattr__(self, name, kwargs.get(name, f.default))
        self.__post_init__()

    def __post_init__(self):
        from .stein.methods import get_recipe
        if not (_is_int(self.num_particles) and self.num_particles >= 1):
            raise ValueError(f"`num_particles` must be a positive int, got {self.num_particles!r}")
        for name in ("alpha", "tolerance"):
            value = getattr(self, name)
            if not (_is_number(value) and 0 < value < float("inf")):
                raise ValueError(f"`{name}` must be a positive finite number, got {value!r}")
        if self.max_steps is not None and not (_is_int(self.max_steps) and self.max_steps >= 1):
            raise ValueError(f"`max_steps` must be a positive int, got {self.max_steps!r}")
        if self.max_wall_time is not None and not (
                _is_number(self.max_wall_time) and 0 < self.max_wall_time < float("inf")):
            raise ValueError(f"`max_wall_time` must be a positive finite number of seconds "
                             f"or None, got {self.max_wall_time!r}")
        for name in ("record_particles", "verbose"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"`{name}` must be True or False, got {getattr(self, name)!r}")
        get_recipe(self.method)
        if isinstance(self.kernel, str) and self.kernel not in KERNELS:
            raise ValueError(f"`kernel` must be one of {KERNELS} or a kernel object, "
                             f"got {self.kernel!r}")
        for name in ("start", "finish"):
            value = getattr(self, name)
            if value is not None:
                if not isinstance(value, (tuple, list)) or not all(callable(p) for p in value):
                    raise ValueError(f"`{name}` must be a tuple of parts (callables such as "
                                     f"Restore()), got {value!r}")
                object.__setattr__(self, name, tuple(value))
        if self.seed is not None and not (_is_int(self.seed) and self.seed >= 0):
            raise ValueError(f"`seed` must be a non-negative int or None, got {self.seed!r}")

    @property
    def recipe(self):
        """The method's recipe with this run's part and budget fields applied."""
        from .stein.methods import get_recipe
        recipe = get_recipe(self.method)
        changes = {name: getattr(self, name) for name in
                   ("formulation", "kernel", "step_rule", "preconditioner", "stopping",
                    "start", "finish") if getattr(self, name) is not None}
        if self.max_steps is not None:
            changes["budget"] = recipe.budget._replace(max_steps=self.max_steps)
        return recipe.replace(**changes) if changes else recipe

    def changed_fields(self) -> dict:
        """The fields whose values differ from the defaults."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if not _same(getattr(self, f.name), f.default)}

    def replace(self, **changes) -> "SvgdOptions":
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values.update(changes)
        return SvgdOptions(**values)

    @classmethod
    def from_solver_options(cls, solver_options, solver_id=None) -> "SvgdOptions":
        """Read the options keyed by ``SvgdSolver.id()`` from a pydrake ``SolverOptions``.

        Only scalar fields can travel this way (SolverOptions holds int, float and str);
        unknown option names raise rather than being silently ignored.
        """
        name = SOLVER_NAME if solver_id is None else solver_id.name()
        every = solver_options.options
        given = dict(every.get(name, {}))
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in given:
            if key in REMOVED_FIELDS:
                raise ValueError(f"`{key}` cannot be set through SolverOptions: it is no longer "
                                 f"an option; use {REMOVED_FIELDS[key]} in SvgdOptions")
            if key in OBJECT_FIELDS:
                raise ValueError(f"`{key}` takes an object and cannot travel through "
                                 "SolverOptions (it holds int, float and str); pass "
                                 "SvgdOptions instead")
        common = every.get("Drake", {})
        if "verbose" not in given and common.get("kPrintToConsole"):
            given["verbose"] = True          # CommonSolverOption.kPrintToConsole
        unknown = sorted(set(given) - set(fields))
        if unknown:
            raise ValueError(f"unknown SVGD option(s) {unknown} in SolverOptions"
                             f"{_time_hint(unknown)}; known: "
                             f"{sorted(fields)}")
        kwargs = {}
        for key, value in given.items():
            default = fields[key].default
            if isinstance(default, bool):
                value = _parse_bool(key, value)
            elif isinstance(default, float) and _is_int(value):
                value = float(value)
            kwargs[key] = value
        return cls(**kwargs)


#: Other solvers' names for a time limit; an unknown field spelt so is pointed to ours.
_TIME_LIMIT_SPELLINGS = ("time_limit", "max_time", "max_cpu_time", "timeout", "wall_time",
                         "time_budget", "max_seconds", "Time limit")


def _time_hint(names) -> str:
    if any(name in _TIME_LIMIT_SPELLINGS for name in names):
        return " (a time budget is `max_wall_time`, in seconds)"
    return ""


def _same(a, b) -> bool:
    try:
        return bool(a is b or a == b)
    except Exception:  # noqa: BLE001  arrays and objects without a plain ==
        return False


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _parse_bool(key: str, value) -> bool:
    if isinstance(value, bool):
        return value
    if _is_int(value) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false", "1", "0"):
        return value.strip().lower() in ("true", "1")
    raise ValueError(f"SolverOptions entry `{key}` must be a boolean (True/False, 1/0, "
                     f"'true'/'false'), got {value!r}")
