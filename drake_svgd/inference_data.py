"""An :class:`~drake_svgd.result.SvgdResult` in the samplers' language: an ArviZ
``InferenceData``.

The draws go under the program's variable names (pydrake ``Variable.get_name()``): the
elements ``q(0)`` … ``q(6)`` of one ``NewContinuousVariables(7, "q")`` call become one
variable ``q`` of shape (7,), ``X(i,j)`` a matrix, and a name used twice gets a suffix
(``x``, ``x_1``). Where the run ended with Metropolis moves (the default's finish), each
particle's chain of fixed-step moves is a chain, so ``arviz.summary`` reports effective
sizes and R-hat; otherwise the particles are one chain of n draws. The cost, the constraint
violation and ``lp = -alpha * cost`` of every draw are sample statistics.

ArviZ is an optional extra (``pip install "drake_svgd[diagnostics]"``), imported only here.
"""
from __future__ import annotations

import re
import warnings
from typing import TYPE_CHECKING, Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

if TYPE_CHECKING:
    from .result import SvgdResult

__all__ = ["VariableGroup", "variable_groups", "variable_names", "metropolis_chains",
           "to_inference_data"]

#: A pydrake element name: a base and one or more indices, ``q(3)`` or ``X(1,2)``.
_INDEXED = re.compile(r"^(?P<base>.*)\((?P<index>\d+(?:\s*,\s*\d+)*)\)$")


class VariableGroup(NamedTuple):
    """One named variable of the ``InferenceData``: the particles' ``columns`` (in C order
    of ``shape``; ``shape == ()`` for a scalar)."""

    name: str
    columns: np.ndarray
    shape: Tuple[int, ...]


def variable_names(result: "SvgdResult") -> List[str]:
    """The names of the particles' columns: the decision variables' ``get_name()`` (also
    for a loaded or unpickled result, ``SvgdResult.variable_names``), or ``x(0)`` … where
    they are unknown (``sample`` on a BatchedProblem)."""
    names = result.variable_names
    if names is None:
        return [f"x({i})" for i in range(result.particles.shape[1])]
    return list(names)


def _parse(name: str) -> Tuple[str, Optional[Tuple[int, ...]]]:
    match = _INDEXED.match(name)
    if match is None:
        return name, None
    index = tuple(int(i) for i in match.group("index").split(","))
    return match.group("base"), index


def _as_grid(entries: Dict[Tuple[int, ...], int]) -> Optional[Tuple[Tuple[int, ...],
                                                                    np.ndarray]]:
    """``(shape, columns in C order)`` when the indices fill a full grid from 0, else None."""
    indices = np.array(list(entries), dtype=int)
    shape = tuple(int(m) + 1 for m in indices.max(axis=0))
    if int(np.prod(shape)) != len(entries):
        return None
    flat = np.ravel_multi_index(indices.T, shape)
    columns = np.empty(len(entries), dtype=int)
    columns[flat] = list(entries.values())
    return shape, columns


def variable_groups(names: Sequence[str]) -> List[VariableGroup]:
    """Group column names into named arrays, names unique, in order of first appearance.

    The elements ``base(i, ...)`` sharing a base and a number of indices form one array
    when their indices fill a grid from 0 (one ``NewContinuousVariables`` call); a second
    element with the same base and index starts a second array (``base_1``). Anything else
    (a plain name, an incomplete grid) is a scalar under its own name.
    """
    copies: Dict[Tuple[str, int], List[Dict[Tuple[int, ...], int]]] = {}
    pieces: List[Tuple[int, str, np.ndarray, Tuple[int, ...]]] = []
    for column, name in enumerate(names):
        base, index = _parse(name)
        if index is None:
            pieces.append((column, name, np.array([column]), ()))
            continue
        family = copies.setdefault((base, len(index)), [])
        home = next((c for c in family if index not in c), None)
        if home is None:
            home = {}
            family.append(home)
        home[index] = column
    for (base, _), family in copies.items():
        for entries in family:
            grid = _as_grid(entries)
            if grid is None:
                pieces += [(column, f"{base}({','.join(map(str, index))})",
                            np.array([column]), ()) for index, column in entries.items()]
            else:
                shape, columns = grid
                pieces.append((int(columns.min()), base, columns, shape))
    used: set = set()
    groups = []
    for _, name, columns, shape in sorted(pieces, key=lambda piece: piece[0]):
        unique, k = name or "x", 0
        while unique in used:
            k += 1
            unique = f"{name or 'x'}_{k}"
        used.add(unique)
        groups.append(VariableGroup(unique, columns, shape))
    return groups


def metropolis_chains(result: "SvgdResult") -> Optional[np.ndarray]:
    """The last Metropolis finish's chains, (n, draws, d), or None where there are none."""
    for report in reversed((result.restoration or {}).get("finish", [])):
        chains = report.get("chains") if isinstance(report, dict) else None
        if chains is not None and np.shape(chains)[1] > 0:
            return np.asarray(chains, dtype=float)
    return None


def _draw_statistics(result: "SvgdResult", draws: np.ndarray) -> Tuple[np.ndarray, ...]:
    """Cost and max violation of every chain draw (chain, draw), evaluated on the run's
    problem in one batch."""
    from .stein.problem import max_violation

    problem = result._problem
    flat = draws.reshape(-1, draws.shape[-1])
    evaluate = getattr(problem, "evaluate_here", problem.evaluate)
    evaluation = evaluate(flat, gradients=False)
    violation = max_violation(evaluation, flat, problem.lower, problem.upper)
    return (np.asarray(evaluation.cost, float).reshape(draws.shape[:2]),
            np.asarray(violation, float).reshape(draws.shape[:2]))


def to_inference_data(result: "SvgdResult") -> Any:
    """An ArviZ ``InferenceData`` of ``result`` (see the module docstring).

    ``posterior``: one variable per :func:`variable_groups` entry, dims ``(chain, draw,
    *shape)``; ``sample_stats``: ``cost``, ``violation`` and ``lp`` (of the chains' draws
    only where the run's program is at hand to evaluate them: not for a loaded or unpickled
    result). With Metropolis chains there is one chain per particle (its draws after the
    burn-in), else one chain of the n particles. ``posterior.attrs["draws"]`` says which
    (``"metropolis_chains"`` or ``"particles"``). ArviZ's ``r_hat`` compares chains that
    start at different particles: it nears 1 only once each chain crosses the whole
    distribution, which the finish's few moves per particle do not aim at (their pooled
    draws are the sample; ``ess`` per chain says how far each moved).
    """
    try:
        with warnings.catch_warnings():
            # ArviZ 0.x announces its 1.0 refactor on import; the ``diagnostics`` extra
            # pins 0.x, whose API this module uses.
            warnings.filterwarnings("ignore", "ArviZ is undergoing", FutureWarning)
            import arviz
    except ImportError as err:
        raise ImportError("to_inference_data() needs ArviZ, an optional extra of drake_svgd: "
                          "pip install 'drake_svgd[diagnostics]' (or pip install arviz)"
                          ) from err
    chains = metropolis_chains(result)
    if chains is None:
        draws, kind = result.particles[None], "particles"
        cost, violation = result.costs[None], result.violations[None]
    else:
        draws, kind = chains, "metropolis_chains"
        # A loaded or unpickled result has no program to evaluate the draws with.
        cost = violation = None
        if result._problem is not None:
            cost, violation = _draw_statistics(result, chains)
    num_chains, num_draws = draws.shape[:2]
    posterior = {group.name: draws[:, :, group.columns].reshape((num_chains, num_draws)
                                                                + group.shape)
                 for group in variable_groups(variable_names(result))}
    alpha = getattr(result.options, "alpha", None)
    alpha = float("nan") if alpha is None else float(alpha)
    sample_stats = (None if cost is None else
                    {"cost": cost, "violation": violation, "lp": -alpha * cost})
    attrs = {"inference_library": "drake_svgd", "draws": kind, "alpha": alpha,
             "status": result.status.value, "num_particles": int(result.particles.shape[0])}
    with warnings.catch_warnings():
        # One chain per particle with fewer draws than particles is this layout, not the
        # transposed array ArviZ's warning suspects.
        warnings.filterwarnings("ignore", r"More chains \(\d+\) than draws", UserWarning)
        return arviz.from_dict(posterior=posterior, sample_stats=sample_stats,
                               posterior_attrs=attrs)
