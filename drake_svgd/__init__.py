"""drake_svgd: distributions of feasible answers to a pydrake MathematicalProgram.

Constrained Stein variational gradient descent (Tabor & Hermans): particles spread like
p(x) ∝ exp(-alpha f(x)) on the program's feasible set.

    from drake_svgd import SvgdSolver, SvgdOptions
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=500, alpha=1.0))
"""
from .options import METHODS, SvgdOptions
from .result import SvgdResult, SvgdStatus
from .solver import SvgdSolver, sample
from .stein.formulations import FORMULATIONS
from .stein.kernels import IndependentKernel, KernelEvaluation, RBFKernel
from .stein.problem import BatchedProblem, CallbackProblem, Evaluation

__all__ = [
    "SvgdSolver", "SvgdOptions", "SvgdResult", "SvgdStatus", "sample", "METHODS",
    "FORMULATIONS", "AddVectorizedCost", "AddVectorizedConstraint",
    "attach_vectorized_evaluator", "RBFKernel", "IndependentKernel", "KernelEvaluation",
    "BatchedProblem", "CallbackProblem", "Evaluation",
]
__version__ = "0.1.0"

_DRAKE_NAMES = {"AddVectorizedCost", "AddVectorizedConstraint", "attach_vectorized_evaluator"}


def __getattr__(name):
    # pydrake is imported only when a Drake-facing name is used, so the Stein core
    # (drake_svgd.stein) stays importable and testable on its own.
    if name in _DRAKE_NAMES:
        from . import evaluators
        return getattr(evaluators, name)
    raise AttributeError(f"module 'drake_svgd' has no attribute {name!r}")
