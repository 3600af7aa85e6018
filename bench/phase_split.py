"""Where a default ``Solve`` spends its time: per phase, and inside each phase per kind of work.

:func:`phase_split` runs ``fn()`` (normally one ``SvgdSolver().Solve``) with timers around
the library's own functions and returns the split. Nothing is replaced: each function is
wrapped by one that records the wall time it takes, and the split is the *exclusive* time of
each wrapped call (its callees that are wrapped too are charged to themselves).

Phases (the outermost wrapped part running):

* ``start``: the recipe's start parts (``FeasibleStart``: restoration, re-seeding);
* ``svgd``: the SVGD loop (``drivers.run``) without ``at_cap``;
* ``at_cap``: the restoration as the penalty reaches its cap;
* ``restore``, ``reseed``, ``moves``: the finish parts;
* ``other``: set-up and the verdict (program read, initial draw, final exact evaluation).

Kinds of work inside a phase:

* ``evaluation``: the program's evaluations (``ProgramAdapter._evaluate``: Drake's AutoDiff
  ``Eval`` calls and the assembly of values and Jacobians);
* ``metric``: the Gauss-Newton metric's assembly and solve (``gauss_newton_matrix``,
  ``solve_on_free``) and the secant update (``SecantCurvature.observe``);
* ``restoration solve``: the Levenberg-Marquardt restoration's factorisation and step
  (``restoration`` module's linear algebra);
* ``kernel``: the RBF kernel's tile passes;
* ``rest``: everything else in the phase (step-rule bookkeeping, the moves' own algebra).

Also counted: evaluations per phase, with and without gradients.
"""
from __future__ import annotations

import contextlib
import functools
import time
from collections import defaultdict
from typing import Callable, Dict, List, Tuple

PHASES = ("start", "svgd", "at_cap", "restore", "reseed", "moves", "other")
KINDS = ("evaluation", "metric", "restoration solve", "kernel", "rest")


def _targets():
    """(owner, attribute, role, label) of every wrapped function. ``role`` is "phase" or
    "kind"; a phase wrapper only counts as a phase when no phase is running yet. Names a
    version of the library does not have are left out (the split of an older checkout
    reads the same)."""
    from drake_svgd import program, solver
    from drake_svgd.stein import drivers, exact, finish, kernels, preconditioners, restoration

    wanted = [
        (finish.FeasibleStart, "__call__", "phase", "start"),
        (solver, "run", "phase", "svgd"),
        (drivers, "_apply_at_cap", "phase", "at_cap"),
        (finish.Restore, "__call__", "phase", "restore"),
        (finish.Reseed, "__call__", "phase", "reseed"),
        (exact.MetropolisMoves, "__call__", "phase", "moves"),
        (program.ProgramAdapter, "_evaluate", "kind", "evaluation"),
        (preconditioners, "gauss_newton_matrix", "kind", "metric"),
        (preconditioners, "solve_on_free", "kind", "metric"),
        (preconditioners, "gauss_newton_direction", "kind", "metric"),
        (preconditioners.SecantCurvature, "observe", "kind", "metric"),
        (restoration, "damped_system", "kind", "restoration solve"),
        (restoration, "damped_step", "kind", "restoration solve"),
        (restoration, "_thin_svd", "kind", "restoration solve"),
        (restoration, "_damped_step", "kind", "restoration solve"),
        (kernels, "_fused_rbf_pass", "kind", "kernel"),
        (kernels, "_rbf_tiles", "kind", "kernel"),
    ]
    return [t for t in wanted if (t[1] in t[0].__dict__ if isinstance(t[0], type)
                                  else hasattr(t[0], t[1]))]


class _Recorder:
    def __init__(self):
        self.seconds: Dict[Tuple[str, str], float] = defaultdict(float)
        self.evaluations: Dict[Tuple[str, bool], int] = defaultdict(int)
        self.phase_stack: List[str] = []
        self.frames: List[list] = []       # [kind, start, time charged to callees]

    def phase(self) -> str:
        return self.phase_stack[-1] if self.phase_stack else "other"

    def wrap(self, fn: Callable, role: str, label: str) -> Callable:
        recorder = self

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            # at_cap runs inside the SVGD loop and is a phase of its own; anything else
            # inside a phase (a restoration inside the start) belongs to that phase.
            opens_phase = role == "phase" and (not recorder.phase_stack or (
                label == "at_cap" and recorder.phase_stack == ["svgd"]))
            if opens_phase:
                recorder.phase_stack.append(label)
            kind = label if role == "kind" else "rest"
            if label == "evaluation":
                gradients = kwargs.get("gradients", args[2] if len(args) > 2 else True)
                recorder.evaluations[(recorder.phase(), bool(gradients))] += 1
            frame = [kind, time.perf_counter(), 0.0]
            recorder.frames.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                recorder.frames.pop()
                elapsed = time.perf_counter() - frame[1]
                recorder.seconds[(recorder.phase(), kind)] += elapsed - frame[2]
                if recorder.frames:
                    recorder.frames[-1][2] += elapsed
                if opens_phase:
                    recorder.phase_stack.pop()

        return timed


@contextlib.contextmanager
def _instrumented(recorder: _Recorder):
    saved = []
    try:
        for owner, name, role, label in _targets():
            original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
            saved.append((owner, name, original))
            setattr(owner, name, recorder.wrap(original, role, label))
        yield
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def phase_split(fn: Callable[[], object]):
    """``(fn()'s result, split)``: ``split["seconds"][phase][kind]``, ``split["wall"]``,
    ``split["evaluations"][phase] = {"with_gradients": k, "values_only": k}``."""
    recorder = _Recorder()
    start = time.perf_counter()
    with _instrumented(recorder):
        result = fn()
    wall = time.perf_counter() - start
    seconds = {p: {k: 0.0 for k in KINDS} for p in PHASES}
    for (phase, kind), s in recorder.seconds.items():
        seconds[phase][kind] += s
    charged = sum(sum(v.values()) for v in seconds.values())
    seconds["other"]["rest"] += max(wall - charged, 0.0)
    evaluations = {p: {"with_gradients": recorder.evaluations[(p, True)],
                       "values_only": recorder.evaluations[(p, False)]} for p in PHASES}
    return result, {"wall": wall, "seconds": seconds, "evaluations": evaluations}


def format_split(split: Dict, label: str = "") -> str:
    """Markdown rows: one per phase with time, share of the wall and its kinds."""
    wall = split["wall"]
    lines = [f"| {label} phase | s | share | " + " | ".join(KINDS) + " | evaluations "
             "(grad / values) |", "|---|---:|---:|" + "---:|" * len(KINDS) + "---:|"]
    for phase in PHASES:
        kinds = split["seconds"][phase]
        total = sum(kinds.values())
        if total < 1e-4:
            continue
        ev = split["evaluations"][phase]
        lines.append(f"| {phase} | {total:.2f} | {100 * total / wall:.0f} % | "
                     + " | ".join(f"{kinds[k]:.2f}" for k in KINDS)
                     + f" | {ev['with_gradients']} / {ev['values_only']} |")
    totals = {k: sum(split["seconds"][p][k] for p in PHASES) for k in KINDS}
    lines.append(f"| all | {wall:.2f} | 100 % | " + " | ".join(
        f"{totals[k]:.2f} ({100 * totals[k] / wall:.0f} %)" for k in KINDS) + " | |")
    return "\n".join(lines)
