"""Scale-out of opaque evaluations: split the particles over a ``concurrent.futures.Executor``.

Bindings the adapter cannot vectorise (the per-particle AutoDiff path: Python functions,
collision queries, Drake's IK constraints) cost one ``evaluator().Eval`` per particle and
dominate a step; they are independent across particles. :class:`ExecutorEvaluation` sends
contiguous chunks of the particles to any executor with ``submit`` (a
``ProcessPoolExecutor`` on one machine, ``distributed.Client(...).get_executor()`` on a
cluster) and reassembles the results in particle order, so a run gives bit-for-bit the
particles of the serial run with the same seed. A solver uses it when built as
``SvgdSolver(executor=..., program_factory=..., max_workers=...)``.

Why a program factory: a ``MathematicalProgram`` (and the plant or scene graph behind its
evaluators) cannot be pickled. Each worker process builds its own copy once from
``program_factory()``, a picklable callable (a module-level function or a
``functools.partial`` of one) returning the program, or an object with a ``prog``
attribute (e.g. ``drake_svgd.problems.arm_ik.make_arm_ik_problem``'s result). The copy is
checked against the caller's program before any evaluation is trusted: its structure
(variables, bindings, their order, paths and columns) and the values of every binding at
a few deterministic probe points inside the box (:func:`probe_points`), in the calling
process and again in each worker, because two programs of the same structure can hold
different Python functions.

The governor: an evaluation is split in at most ``max_workers`` chunks, and the calling
process evaluates one of them itself while the executor runs the others (as the calling
thread does in Drake's ``Parallelism``), so ``max_workers`` is the number of processes
working at once. Default: the executor's worker count plus this process (else
``os.cpu_count()``). On a 2-core machine ``max_workers=2`` with a one-process pool keeps
both cores busy and ships half the particles.
"""
from __future__ import annotations

import os
import uuid
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["ExecutorEvaluation", "program_from_factory", "adapter_signature",
           "probe_points", "PARALLEL_KINDS"]

#: Evaluation paths sent to the executor. Matrix and expression paths are already
#: vectorised in numpy (microseconds for all particles): shipping them would only add
#: transfer time.
PARALLEL_KINDS = ("generic",)

# Worker-side cache: one adapter per run token, built on the first chunk a process sees.
_WORKER_ADAPTERS: Dict[str, Any] = {}
_WORKER_CACHE_SIZE = 4


def program_from_factory(program_factory: Callable[[], Any]):
    """Call the factory; accept a ``MathematicalProgram`` or an object with ``.prog``."""
    from pydrake.solvers import MathematicalProgram
    built = program_factory()
    prog = built if isinstance(built, MathematicalProgram) else getattr(built, "prog", None)
    if not isinstance(prog, MathematicalProgram):
        raise TypeError(f"`program_factory` must return a MathematicalProgram (or an object "
                        f"with a `prog` attribute holding one); it returned "
                        f"{type(built).__name__}")
    return prog


def adapter_signature(adapter) -> Tuple:
    """What must agree between the caller's program and a worker's copy.

    Variable names, and per binding its label (type, description), evaluation path and
    program columns, in evaluation order.
    """
    def entries(es):
        return tuple((e.name, e.kernel.kind, tuple(int(i) for i in e.idx)) for e in es)

    names = tuple(v.get_name() for v in adapter.decision_variables)
    return (adapter.num_vars, names, entries(adapter._costs), entries(adapter._constraints),
            adapter.num_equalities, adapter.num_inequalities)


#: Relative and absolute tolerance of the probe comparison: the same code on the same
#: floats gives identical values; a different function differs far beyond this.
_PROBE_RTOL, _PROBE_ATOL = 1e-9, 1e-12


def probe_points(adapter, num_points: int = 3) -> np.ndarray:
    """Deterministic points (num_points, d) strictly inside the program's box.

    Coordinate j of point k sits at the fraction ``t = 0.1 + 0.8 frac(0.5 + phi (k d + j + 1))``
    (phi the golden ratio, so no two coordinates share a fraction) of a finite box side,
    ``2 t`` inside a one-sided bound, and at the program's initial guess (0 where unset)
    plus ``2 t - 1`` where unbounded. ``(1 - t) lower + t upper`` cannot overflow for
    bounds near the largest float.
    """
    d = adapter.num_vars
    lower = np.asarray(adapter.lower, float)
    upper = np.asarray(adapter.upper, float)
    guess = np.asarray(getattr(adapter, "initial_guess", np.zeros(d)), float)
    center = np.where(np.isfinite(guess), guess, 0.0)
    k = np.arange(num_points)[:, None]
    j = np.arange(d)[None, :]
    t = 0.1 + 0.8 * ((0.5 + 0.6180339887498949 * (k * d + j + 1)) % 1.0)
    lo, up = np.isfinite(lower), np.isfinite(upper)
    with np.errstate(invalid="ignore", over="ignore"):
        P = np.where(lo & up, (1.0 - t) * lower + t * upper,
                     np.where(lo, lower + 2.0 * t,
                              np.where(up, upper - 2.0 * t, center + 2.0 * t - 1.0)))
    return np.clip(P, lower, upper)


def probe_values(adapter, P: np.ndarray) -> List[Any]:
    """Each binding's raw output at ``P`` (costs, then constraints); an exception's type
    name where a binding raises there."""
    out = []
    for e in list(adapter._costs) + list(adapter._constraints):
        try:
            with np.errstate(all="ignore"):
                vals, _ = e.kernel(P[:, e.idx], False)
            out.append(np.asarray(vals, float))
        except Exception as exc:  # noqa: BLE001  compared, not hidden: both must raise
            out.append(type(exc).__name__)
    return out


def _probe_mismatch(adapter, P: np.ndarray, expected: List[Any]) -> Optional[str]:
    """Which binding of ``adapter`` differs from ``expected`` at the probe points, or None."""
    got = probe_values(adapter, P)
    labels = ([("cost", e.name) for e in adapter._costs]
              + [("constraint", e.name) for e in adapter._constraints])
    for (kind, name), a, b in zip(labels, expected, got):
        if isinstance(a, str) or isinstance(b, str):
            if isinstance(a, str) and isinstance(b, str) and a == b:
                continue
            return (f"{kind} binding {name} differs at the probe points {P.tolist()}: the "
                    f"program gives {a if isinstance(a, str) else 'values'}, the factory's "
                    f"{b if isinstance(b, str) else 'values'}")
        if a.shape != b.shape:
            return (f"{kind} binding {name}: output shape {a.shape} at the probe points, "
                    f"the factory's {b.shape}")
        close = np.isclose(a, b, rtol=_PROBE_RTOL, atol=_PROBE_ATOL, equal_nan=True)
        if not close.all():
            p = int(np.argwhere(~close)[0][0])
            return (f"{kind} binding {name} values differ at probe point {p} "
                    f"(x = {P[p].tolist()}): the program gives {a[p].tolist()}, the "
                    f"factory's {b[p].tolist()}; the factory must build the same "
                    f"functions, not only the same structure")
    return None


def _describe_mismatch(expected: Tuple, got: Tuple) -> str:
    labels = ("number of decision variables", "decision variable names", "cost bindings",
              "constraint bindings", "number of equality rows", "number of inequality rows")
    for label, a, b in zip(labels, expected, got):
        if a != b:
            if isinstance(a, tuple) and isinstance(b, tuple) and label.endswith("bindings"):
                if len(a) != len(b):
                    return f"{label}: the program has {len(a)}, the factory's has {len(b)}"
                for i, (x, y) in enumerate(zip(a, b)):
                    if x != y:
                        return (f"{label} [{i}]: the program has {x[0]!r} ({x[1]} path, "
                                f"columns {list(x[2])}), the factory's has {y[0]!r} "
                                f"({y[1]} path, columns {list(y[2])})")
            return f"{label}: the program has {a!r}, the factory's has {b!r}"
    return "unknown difference"


def _worker_adapter(token: str, program_factory: Callable, signature: Tuple,
                    probe: Tuple[np.ndarray, List[Any]]):
    adapter = _WORKER_ADAPTERS.get(token)
    if adapter is None:
        from .program import ProgramAdapter
        adapter = ProgramAdapter(program_from_factory(program_factory))
        got = adapter_signature(adapter)
        problem = (_describe_mismatch(signature, got) if got != signature
                   else _probe_mismatch(adapter, *probe))
        if problem is not None:
            raise ValueError("`program_factory` built a program that does not match the one "
                             "being solved (in a worker process): " + problem)
        while len(_WORKER_ADAPTERS) >= _WORKER_CACHE_SIZE:
            _WORKER_ADAPTERS.pop(next(iter(_WORKER_ADAPTERS)))
        _WORKER_ADAPTERS[token] = adapter
    return adapter


def _evaluate_chunk(token: str, program_factory: Callable, signature: Tuple,
                    probe: Tuple[np.ndarray, List[Any]], cost_indices: Sequence[int],
                    constraint_indices: Sequence[int],
                    X: np.ndarray, gradients: bool) -> List[Tuple[np.ndarray, Any]]:
    """Worker side: the raw kernel outputs of the selected bindings at particles ``X``."""
    adapter = _worker_adapter(token, program_factory, signature, probe)
    return _evaluate_entries(adapter, cost_indices, constraint_indices, X, gradients)


def _evaluate_entries(adapter, cost_indices, constraint_indices, X, gradients):
    """The same code in a worker and in the calling process (bit-identical results)."""
    out = []
    for entries, indices in ((adapter._costs, cost_indices),
                             (adapter._constraints, constraint_indices)):
        for i in indices:
            e = entries[i]
            vals, J = e.kernel(X[:, e.idx], gradients)
            out.append((np.asarray(vals), None if J is None else np.asarray(J)))
    return out


class ExecutorEvaluation:
    """Evaluate a program's opaque bindings over an executor, particles split in chunks.

    Parameters
    ----------
    executor : concurrent.futures.Executor
        Anything with ``submit(fn, *args) -> future``; e.g. ``ProcessPoolExecutor`` or
        ``distributed.Client.get_executor()``. Not shut down here: the caller owns it.
    program_factory : callable
        Picklable, no arguments, returns the same program in each worker (see module doc).
    max_workers : int, optional
        At most this many chunks per evaluation, this process evaluating one (the
        governor): ``max_workers - 1`` chunks go to the executor.
    min_chunk : int
        Fewest particles per chunk: below that, the transfer costs more than it saves, so
        fewer chunks are used (one chunk: evaluated in this process).
    """

    def __init__(self, executor, program_factory: Callable, max_workers: Optional[int] = None,
                 min_chunk: int = 2):
        if executor is None or not callable(getattr(executor, "submit", None)):
            raise TypeError(f"`executor` must be a concurrent.futures.Executor (with submit()), "
                            f"got {type(executor).__name__}")
        if program_factory is None:
            raise ValueError("an `executor` needs a `program_factory`: a MathematicalProgram "
                             "cannot be pickled, so each worker builds its own copy from a "
                             "picklable callable that returns it")
        if not callable(program_factory):
            raise TypeError(f"`program_factory` must be callable, got "
                            f"{type(program_factory).__name__}")
        if max_workers is None:
            pool = getattr(executor, "_max_workers", None)
            max_workers = pool + 1 if pool else (os.cpu_count() or 1)
        if not (isinstance(max_workers, int) and max_workers >= 1):
            raise ValueError(f"`max_workers` must be a positive int, got {max_workers!r}")
        self.executor = executor
        self.program_factory = program_factory
        self.max_workers = int(max_workers)
        self.min_chunk = int(min_chunk)
        self.token = uuid.uuid4().hex
        self.signature: Optional[Tuple] = None
        self.probe: Optional[Tuple[np.ndarray, List[Any]]] = None
        self._adapter = None
        self.cost_indices: List[int] = []
        self.constraint_indices: List[int] = []
        self.num_submitted = 0

    def attach(self, adapter) -> None:
        """Check the factory's program against ``adapter``'s and pick the bindings to ship."""
        from .program import ProgramAdapter
        signature = adapter_signature(adapter)
        local = ProgramAdapter(program_from_factory(self.program_factory))
        got = adapter_signature(local)
        if got != signature:
            raise ValueError("`program_factory` builds a program that does not match the one "
                             "being solved: " + _describe_mismatch(signature, got))
        P = probe_points(adapter)
        expected = probe_values(adapter, P)
        problem = _probe_mismatch(local, P, expected)
        if problem is not None:
            raise ValueError("`program_factory` builds a program that does not match the one "
                             "being solved: " + problem)
        self.probe = (P, expected)
        self.signature = signature
        self._adapter = adapter
        self.cost_indices = [i for i, e in enumerate(adapter._costs)
                             if e.kernel.kind in PARALLEL_KINDS]
        self.constraint_indices = [i for i, e in enumerate(adapter._constraints)
                                   if e.kernel.kind in PARALLEL_KINDS]

    @property
    def active(self) -> bool:
        return bool(self.cost_indices or self.constraint_indices)

    def num_chunks(self, n: int) -> int:
        return max(1, min(self.max_workers, n // max(self.min_chunk, 1)))

    def evaluate(self, X: np.ndarray, gradients: bool) -> Optional[Dict[Tuple[bool, int], Any]]:
        """``{(is_cost, index): (values (n, m), jacobian or None)}``, or None to stay local."""
        if self.signature is None:
            raise RuntimeError("ExecutorEvaluation.attach(adapter) must be called first")
        n = X.shape[0]
        chunks = self.num_chunks(n)
        if not self.active or chunks < 2:
            return None
        bounds = np.linspace(0, n, chunks + 1).astype(int)
        futures = []
        try:
            for a, b in zip(bounds[:-2], bounds[1:-1]):
                futures.append(self.executor.submit(
                    _evaluate_chunk, self.token, self.program_factory, self.signature,
                    self.probe,
                    self.cost_indices, self.constraint_indices,
                    np.ascontiguousarray(X[a:b]), gradients))
            self.num_submitted += len(futures)
            # The last chunk here, while the workers run theirs.
            mine = _evaluate_entries(self._adapter, self.cost_indices,
                                     self.constraint_indices,
                                     np.ascontiguousarray(X[bounds[-2]:]), gradients)
            parts = [f.result() for f in futures] + [mine]
        except Exception as exc:
            for f in futures:
                f.cancel()
            # Pickling fails at submit (Dask) or inside the future (process pool).
            text = f"{type(exc).__name__} {exc}".lower()
            if "pickl" in text or "serializ" in text:
                raise TypeError(f"`program_factory` could not be sent to the executor's "
                                f"workers ({type(exc).__name__}: {exc}); use a module-level "
                                "function or a functools.partial of one") from exc
            raise
        keys = ([(True, i) for i in self.cost_indices]
                + [(False, i) for i in self.constraint_indices])
        out = {}
        for k, key in enumerate(keys):
            vals = np.concatenate([p[k][0] for p in parts], axis=0)
            J = None if not gradients else np.concatenate([p[k][1] for p in parts], axis=0)
            out[key] = (vals, J)
        return out
