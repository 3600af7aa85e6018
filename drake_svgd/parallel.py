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

import concurrent.futures
import concurrent.futures.process
import contextlib
import os
import pickle
import re
import signal
import threading
import time
import uuid
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

__all__ = ["ExecutorEvaluation", "program_from_factory", "adapter_signature",
           "probe_points", "PARALLEL_KINDS", "Chunk", "Redraw", "WorkerTimeout",
           "check_timeout"]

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


def _probe_mismatch(adapter, P: np.ndarray, expected: List[Any],
                    other: str = "the factory's",
                    advice: str = "; the factory must build the same functions, not only "
                                  "the same structure") -> Optional[str]:
    """Which binding of ``adapter`` differs from ``expected`` at the probe points, or None
    (``other`` names where ``adapter``'s values come from)."""
    got = probe_values(adapter, P)
    labels = ([("cost", e.name) for e in adapter._costs]
              + [("constraint", e.name) for e in adapter._constraints])
    for (kind, name), a, b in zip(labels, expected, got):
        if isinstance(a, str) or isinstance(b, str):
            if isinstance(a, str) and isinstance(b, str) and a == b:
                continue
            return (f"{kind} binding {name} differs at the probe points {P.tolist()}: the "
                    f"program gives {a if isinstance(a, str) else 'values'}, {other} "
                    f"{b if isinstance(b, str) else 'values'}")
        if a.shape != b.shape:
            return (f"{kind} binding {name}: output shape {a.shape} at the probe points, "
                    f"{other} {b.shape}")
        close = np.isclose(a, b, rtol=_PROBE_RTOL, atol=_PROBE_ATOL, equal_nan=True)
        if not close.all():
            p = int(np.argwhere(~close)[0][0])
            return (f"{kind} binding {name} values differ at probe point {p} "
                    f"(x = {P[p].tolist()}): the program gives {a[p].tolist()}, {other} "
                    f"{b[p].tolist()}{advice}")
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
            evicted = next(iter(_WORKER_ADAPTERS))
            _WORKER_ADAPTERS.pop(evicted)
            _WORKER_REDRAWS.pop(evicted, None)
        _WORKER_ADAPTERS[token] = adapter
    return adapter


class Redraw(NamedTuple):
    """A stochastic objective's redraw as the workers replay it.

    ``hook`` is ``before_step`` pickled once at the start of the run (so a hook that keeps
    state, e.g. a generator it draws from, starts each worker where the caller's started);
    ``step`` is the last step index the caller has redrawn for (-1: none yet). A worker
    calls its copy of the hook for every step it has not seen, in order, before it
    evaluates: its program then holds the caller's objective of that step.
    """

    hook: bytes
    step: int


class Chunk(NamedTuple):
    """Where a chunk sits in an evaluation, and what its worker does besides evaluating."""

    start: int                       # global index of its first particle
    stop: int
    timeout: Optional[float]         # seconds the worker may spend on it (None: no limit)
    redraw: Optional[Redraw] = None


# Worker-side: per run token, [the unpickled before_step, the last step it was called for].
_WORKER_REDRAWS: Dict[str, list] = {}
# Worker-side: the binding being evaluated (named when a chunk is interrupted).
_CURRENT = [None]


class WorkerTimeout(TimeoutError):
    """A worker did not finish its chunk in time (see ``ExecutorEvaluation``'s ``timeout``)."""


class _ChunkTimeout(BaseException):
    """Raised in a worker's main thread by its alarm (a BaseException, so a user's
    ``except Exception`` inside a cost does not swallow it)."""


def _replay(token: str, redraw: Redraw) -> bool:
    """Bring this worker's objective to ``redraw.step``; True when it changed."""
    state = _WORKER_REDRAWS.get(token)
    if state is None:
        state = _WORKER_REDRAWS[token] = [pickle.loads(redraw.hook), -1]
    if state[1] >= redraw.step:
        return False
    for step in range(state[1] + 1, redraw.step + 1):
        state[0](step)
        state[1] = step
    return True


@contextlib.contextmanager
def _alarm(seconds: Optional[float]):
    """Interrupt the chunk after ``seconds`` (a ``_ChunkTimeout`` at the next Python line,
    also out of a ``time.sleep``), where this process's alarm is free: in its main thread
    (a process pool's worker; not a Dask worker's task thread) with no timer or handler of
    someone else's. The previous handler is restored."""
    usable = (seconds is not None and hasattr(signal, "setitimer")
              and threading.current_thread() is threading.main_thread()
              and signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
              and signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, signal.SIG_IGN, None))
    if not usable:
        yield
        return

    def interrupt(signum, frame):
        raise _ChunkTimeout()

    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


#: The generic kernel's wording for the particle that raised (``evaluators._GenericKernel``).
_AT_PARTICLE = re.compile(r"raised at particle (\d+):")


def _with_global_index(exc: BaseException, chunk: Chunk, where: str) -> BaseException:
    """``exc`` with a chunk's particle index made global and where it ran appended; of
    the same type where it can be built (otherwise a RuntimeError)."""
    text = str(exc)
    match = _AT_PARTICLE.search(text)
    if match is not None:
        p = int(match.group(1)) + chunk.start
        text = f"{text[:match.start(1)]}{p}{text[match.end(1):]}"
    text = f"{text} ({where}, particles {chunk.start}-{chunk.stop - 1})"
    try:
        return type(exc)(text)
    except Exception:  # noqa: BLE001  an exception type with another signature
        return RuntimeError(text)


def _evaluate_chunk(token: str, program_factory: Callable, signature: Tuple,
                    probe: Tuple[np.ndarray, List[Any]], cost_indices: Sequence[int],
                    constraint_indices: Sequence[int], X: np.ndarray, gradients: bool,
                    chunk: Chunk):
    """Worker side: the raw kernel outputs of the selected bindings at particles ``X``, and
    the shipped bindings' values at the probe points when this worker has just replayed a
    redraw (else None), for the caller to check against its own."""
    adapter = _worker_adapter(token, program_factory, signature, probe)
    probed = None
    if chunk.redraw is not None and _replay(token, chunk.redraw):
        probed = _shipped_values(adapter, cost_indices, constraint_indices, probe[0])
    try:
        with _alarm(chunk.timeout):
            out = _evaluate_entries(adapter, cost_indices, constraint_indices, X, gradients)
    except _ChunkTimeout:
        raise WorkerTimeout(f"binding {_CURRENT[0]} did not return within {chunk.timeout:g} s "
                           f"at particles {chunk.start}-{chunk.stop - 1} (worker pid "
                           f"{os.getpid()}); it was interrupted there") from None
    except Exception as exc:
        raise _with_global_index(exc, chunk, f"in worker pid {os.getpid()}") from exc
    return out, probed


def _evaluate_entries(adapter, cost_indices, constraint_indices, X, gradients):
    """The same code in a worker and in the calling process (bit-identical results)."""
    out = []
    for entries, indices in ((adapter._costs, cost_indices),
                             (adapter._constraints, constraint_indices)):
        for i in indices:
            e = entries[i]
            _CURRENT[0] = e.name
            vals, J = e.kernel(X[:, e.idx], gradients)
            out.append((np.asarray(vals), None if J is None else np.asarray(J)))
    return out


def _shipped_values(adapter, cost_indices, constraint_indices, P: np.ndarray) -> list:
    """The shipped bindings' values at ``P`` (costs, then constraints)."""
    with np.errstate(all="ignore"):
        return [np.asarray(v, float) for v, _ in
                _evaluate_entries(adapter, cost_indices, constraint_indices, P, False)]


#: Without a ``timeout``: a worker is given this many times as long as this process took
#: for its own chunk of the same size, and at least ``_LEAST_PATIENCE`` seconds.
_PATIENCE_FACTOR, _LEAST_PATIENCE = 100.0, 60.0
#: Seconds the running chunks get to finish after Ctrl-C before a process pool's workers
#: are ended (so the interpreter, which joins them at exit, can exit).
_INTERRUPT_GRACE = 2.0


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
    timeout : float, optional
        Seconds a worker may take for its chunk beyond the time this process took for its
        own. A worker of a process pool is interrupted in the binding it is in after that
        long and the run ends naming the worker, the binding and the particles; one that
        cannot be interrupted (a hang in compiled code, a Dask worker's thread) is
        abandoned: its chunk cancelled and, for a process pool, the pool's processes
        ended so the pool can still be shut down. Default: 100 times this process's own
        chunk time, at least 60 s, and at most ``time_budget``.
    time_budget : float, optional
        The run's time budget (``SvgdOptions.max_wall_time``): a worker that has not
        answered after that long has spent it all, so the default timeout is not longer.
    """

    def __init__(self, executor, program_factory: Callable, max_workers: Optional[int] = None,
                 min_chunk: int = 2, timeout: Optional[float] = None,
                 time_budget: Optional[float] = None):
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
        check_timeout(timeout)
        self.executor = executor
        self.program_factory = program_factory
        self.max_workers = int(max_workers)
        self.min_chunk = int(min_chunk)
        self.timeout = None if timeout is None else float(timeout)
        self.time_budget = None if time_budget is None else float(time_budget)
        self.token = uuid.uuid4().hex
        self.signature: Optional[Tuple] = None
        self.probe: Optional[Tuple[np.ndarray, List[Any]]] = None
        self._adapter = None
        self.cost_indices: List[int] = []
        self.constraint_indices: List[int] = []
        self.num_submitted = 0
        self._redraw: Optional[Redraw] = None
        self._redrawn_probe: Optional[list] = None
        self._own_seconds = 0.0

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
        noisy = _probe_mismatch(adapter, P, expected, other="evaluated again at the same "
                                "points it gives", advice="")
        if noisy is not None:
            raise ValueError(
                "the program is not deterministic, so chunks evaluated in the workers cannot "
                "agree with this process (the program itself, not the factory, differs from "
                "one evaluation to the next): " + noisy + "; draw the noise from a seed (a "
                "redraw per step through `before_step`, which the workers replay) or solve "
                "without an executor")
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

    def replay_redraws(self, before_step: Callable[[int], None]) -> None:
        """Send ``before_step`` to the workers, which replay it (see :class:`Redraw`).

        Raises TypeError, naming ``before_step``, when it cannot be pickled.
        """
        try:
            hook = pickle.dumps(before_step)
        except Exception as exc:  # noqa: BLE001  any reason it cannot travel
            raise TypeError(
                f"`before_step` must be picklable to reach the executor's workers, which "
                f"redraw the objective themselves ({type(exc).__name__}: {exc}); use a "
                "module-level function (or a functools.partial of one) that changes state "
                "the factory's program reads, the same at the same step index") from exc
        self._redraw = Redraw(hook, -1)

    def redrawn(self, step: int) -> None:
        """The caller has redrawn the objective for ``step``: the workers follow, and their
        values at the probe points are checked against this process's."""
        if self._redraw is None:
            raise RuntimeError("ExecutorEvaluation.replay_redraws(before_step) must be called "
                               "before redrawn(step)")
        self._redraw = self._redraw._replace(step=int(step))
        self._redrawn_probe = _shipped_values(self._adapter, self.cost_indices,
                                              self.constraint_indices, self.probe[0])

    @property
    def active(self) -> bool:
        return bool(self.cost_indices or self.constraint_indices)

    def num_chunks(self, n: int) -> int:
        return max(1, min(self.max_workers, n // max(self.min_chunk, 1)))

    def _patience(self, own_seconds: float) -> float:
        if self.timeout is not None:
            return self.timeout
        patience = max(_LEAST_PATIENCE, _PATIENCE_FACTOR * own_seconds)
        return patience if self.time_budget is None else min(patience, self.time_budget)

    def _shipped_names(self) -> str:
        names = ([self._adapter._costs[i].name for i in self.cost_indices]
                 + [self._adapter._constraints[i].name for i in self.constraint_indices])
        return ", ".join(names)

    def evaluate(self, X: np.ndarray, gradients: bool) -> Optional[Dict[Tuple[bool, int], Any]]:
        """``{(is_cost, index): (values (n, m), jacobian or None)}``, or None to stay local."""
        if self.signature is None:
            raise RuntimeError("ExecutorEvaluation.attach(adapter) must be called first")
        n = X.shape[0]
        chunks = self.num_chunks(n)
        if not self.active or chunks < 2:
            return None
        bounds = np.linspace(0, n, chunks + 1).astype(int)
        sent = [Chunk(int(a), int(b), self._patience(self._own_seconds), self._redraw)
                for a, b in zip(bounds[:-2], bounds[1:-1])]
        own = Chunk(int(bounds[-2]), n, None)
        futures = []
        try:
            for c in sent:
                futures.append(self.executor.submit(
                    _evaluate_chunk, self.token, self.program_factory, self.signature,
                    self.probe, self.cost_indices, self.constraint_indices,
                    np.ascontiguousarray(X[c.start:c.stop]), gradients, c))
            self.num_submitted += len(futures)
            # The last chunk here, while the workers run theirs.
            began = time.perf_counter()
            try:
                mine = _evaluate_entries(self._adapter, self.cost_indices,
                                         self.constraint_indices,
                                         np.ascontiguousarray(X[own.start:]), gradients)
            except Exception as exc:
                raise _with_global_index(exc, own, "in this process") from exc
            self._own_seconds = time.perf_counter() - began
            parts = self._collect(futures, sent) + [mine]
        except BaseException as exc:
            self._abandon(futures, hung=False, interrupted=not isinstance(exc, Exception))
            # Pickling fails at submit (Dask) or inside the future (process pool).
            text = f"{type(exc).__name__} {exc}".lower()
            if isinstance(exc, Exception) and ("pickl" in text or "serializ" in text):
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

    def _collect(self, futures, sent: List[Chunk]) -> list:
        """The workers' outputs in chunk order; a worker's error, a dead worker or one
        that does not answer in time as a named error."""
        wait = self._patience(self._own_seconds)
        # A little beyond the worker's own alarm, so its message (naming the binding)
        # arrives first where it can.
        done, late = concurrent.futures.wait(
            futures, timeout=wait + max(1.0, 0.1 * wait),
            return_when=concurrent.futures.FIRST_EXCEPTION)
        for f, c in zip(futures, sent):
            if f in done and f.exception() is not None:
                raise self._worker_error(f.exception(), c)
        if late:
            c = next(c for f, c in zip(futures, sent) if f in late)
            who = self._who(late)
            self._abandon(futures, hung=True, interrupted=False)
            raise WorkerTimeout(
                f"{who} did not answer within {wait:g} s (beyond this "
                f"process's own chunk) while evaluating {self._shipped_names()} at particles "
                f"{c.start}-{c.stop - 1}; the run is ended. {self._fate()}")
        parts = []
        for f, c in zip(futures, sent):
            values, probed = f.result()
            if probed is not None:
                self._check_redraw(probed, c)
            parts.append(values)
        return parts

    def _worker_error(self, exc: BaseException, chunk: Chunk):
        """A dead process pool worker named with what it was evaluating; other errors as
        they came (a worker's own are already named and indexed)."""
        if isinstance(exc, concurrent.futures.process.BrokenProcessPool):
            return concurrent.futures.process.BrokenProcessPool(
                f"a worker process of the pool died while evaluating {self._shipped_names()} "
                f"at particles {chunk.start}-{chunk.stop - 1} ({exc}); the run is ended, and "
                "the pool cannot run new work: shut it down and make a new one")
        return exc

    def _who(self, late) -> str:
        """The workers that have not answered, as far as the executor says."""
        processes = getattr(self.executor, "_processes", None)
        if isinstance(self.executor, concurrent.futures.ProcessPoolExecutor) and processes:
            return f"a worker of the process pool (pids {sorted(processes)})"
        client = getattr(self.executor, "_client", None)
        if client is not None:
            try:
                busy = sorted(w for w, keys in client.processing().items()
                              if any("_evaluate_chunk" in str(k) for k in keys))
            except Exception:  # noqa: BLE001  the scheduler may be gone: say less
                busy = []
            if busy:
                return f"Dask worker {', '.join(busy)}"
            return "a Dask worker"
        return f"{len(late)} chunk(s) on the executor"

    def _fate(self) -> str:
        if isinstance(self.executor, concurrent.futures.ProcessPoolExecutor):
            return ("The pool's processes were ended so the pool can be shut down; it cannot "
                    "run new work: make a new one.")
        return ("Its chunks were cancelled; a task already running keeps its worker busy "
                "until it returns (restart the workers, e.g. client.restart(), if it never "
                "does).")

    def _abandon(self, futures, hung: bool, interrupted: bool) -> None:
        """Cancel the chunks that have not started; the running ones of an error finish on
        their own. A process pool whose worker is hung (``hung``), or still busy after a
        short grace following Ctrl-C (``interrupted``), has its processes ended: the
        interpreter joins a pool's workers when it exits, and so does ``shutdown``."""
        for f in futures:
            f.cancel()
        running = [f for f in futures if not f.done()]
        if not running or not (hung or interrupted):
            return
        if interrupted and not hung:
            concurrent.futures.wait(running, timeout=_INTERRUPT_GRACE)
            if all(f.done() for f in running):
                return
        if isinstance(self.executor, concurrent.futures.ProcessPoolExecutor):
            _end_pool_processes(self.executor)

    def _check_redraw(self, probed: list, chunk: Chunk) -> None:
        """A worker's values at the probe points after its redraw must be this process's."""
        P = self.probe[0]
        names = ([self._adapter._costs[i].name for i in self.cost_indices]
                 + [self._adapter._constraints[i].name for i in self.constraint_indices])
        for name, here, there in zip(names, self._redrawn_probe, probed):
            close = (np.isclose(here, there, rtol=_PROBE_RTOL, atol=_PROBE_ATOL,
                                equal_nan=True).all(axis=1)
                     if here.shape == there.shape else np.zeros(len(P), dtype=bool))
            if not close.all():
                k = int(np.flatnonzero(~close)[0])
                raise ValueError(
                    f"`before_step` does not reach the workers: after the redraw of step "
                    f"{self._redraw.step}, binding {name} gives {here[k].tolist()} at probe "
                    f"point {k} (x = {P[k].tolist()}) in this process and "
                    f"{there[k].tolist() if here.shape == there.shape else there.shape} in "
                    f"the worker of particles {chunk.start}-{chunk.stop - 1}; the redraw "
                    "must change state that the factory's program reads (e.g. a "
                    "module-level variable set by a module-level before_step), the same at "
                    "the same step index")


def check_timeout(timeout) -> None:
    """A worker timeout is None or a positive finite number of seconds."""
    if timeout is not None and not (
            isinstance(timeout, (int, float)) and not isinstance(timeout, bool)
            and 0 < timeout < float("inf")):
        raise ValueError(f"`worker_timeout` must be a positive finite number of seconds or "
                         f"None, got {timeout!r}")


def _end_pool_processes(executor) -> List[int]:
    """End a process pool's worker processes (terminate, then kill); their pids."""
    processes = list(getattr(executor, "_processes", {}).values())
    for p in processes:
        p.terminate()
    for p in processes:
        p.join(2.0)
        if p.is_alive():
            p.kill()
            p.join(2.0)
    return [p.pid for p in processes]
