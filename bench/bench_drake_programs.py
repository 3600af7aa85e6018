#!/usr/bin/env python
"""SVGD's default against SNOPT and IPOPT multi-start on the Drake program suite.

For every program of ``drake_svgd.problems.drake_programs`` and every size n, from the SAME
n starts (the program's seeded sampler): SNOPT from each start, IPOPT from each start, and
``SvgdSolver().Solve(prog, initial_guess=starts, SvgdOptions(num_particles=n, alpha=...,
seed=0))`` with every other option at its default. ``--option key=value`` (repeatable) adds
a second SVGD row with those extra ``SvgdOptions`` fields, so another recipe is compared on
the same starts; ``--skip-default`` leaves the default row out.

Every answer is judged by the program itself: feasible means
``prog.CheckSatisfied(prog.GetAllConstraints(), x, 1e-6)`` (bounding boxes included), for
every SNOPT/IPOPT answer and every SVGD particle (SVGD's own ``result.feasible`` is not
used). Per row: feasible count, distinct feasible answers (``count_distinct`` at the
program's ``distinct_tolerance``), mean cost over the feasible ones, wall time, status
(SVGD: ``result.status`` and gradient steps; an exception is caught and its type and
message are the status: a crash is a result of the comparison, not a reason to stop).

Usage::

    python bench/bench_drake_programs.py [--programs ik_shelf hs71 ...] [--n 20 ...]
        [--full] [--option max_steps=500 ...] [--skip-default] [--seed 0] [--repeat 1]
        [--solvers snopt ipopt] [--json bench/results/drake_programs.json]

Quick: n = 20 for every program (the cart-pole: n = 10); ``--full`` adds n = 50 and 100
for the IK programs. ``--repeat k`` runs every solver k times on its starts and reports the
fastest wall time (the answers are the same each time: every solver here is deterministic
from its starts); on a shared 2-core machine one run's wall time varies by 20-40 %.

Trajectory programs (``DirectCollocation``, ``KinematicTrajectoryOptimization``) get two
more things in the same run. A second start kind for the KinematicTrajectoryOptimization
programs: ``guess`` starts are a Gaussian draw (std 1, reflected into the box) around the
program's own initial guess, beside the program's sampler (``draw``). And the split of
SVGD's run (``bench/phase_split.py``: per phase, how much is Drake's evaluation, the
metric's solves, the restoration's solves, the kernel), with the number of evaluations,
beside SNOPT's number of function evaluations (counted by a visualization callback on a
clone of the program, in an untimed pass), so a SNOPT iteration's cost reads against one of
SVGD's steps. The last table gives per (program, starts, n) the walls, SVGD's wall over
SNOPT's and IPOPT's, feasible and converged.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import sys
import time
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from phase_split import format_split, phase_split  # noqa: E402
from reporting import best_of, write_json  # noqa: E402

from drake_svgd import SvgdOptions, SvgdSolver, multistart  # noqa: E402
from drake_svgd.problems.drake_programs import BUILDERS, DrakeProgram  # noqa: E402
from drake_svgd.stein.initial import initial_particles  # noqa: E402

TOLERANCE = 1e-6
QUICK_SIZES = (20,)
#: Quick sizes where they differ (the cart-pole's dynamics make each evaluation expensive).
PROGRAM_SIZES = {"cartpole_swingup": (10,)}
#: Extra sizes of ``--full``, for the programs named here only.
FULL_SIZES = {"ik_shelf": (50, 100), "ik_shelf_point": (50, 100)}
#: Trajectory programs: their rows get the phase split and SNOPT's evaluation count.
TRAJECTORY_PROGRAMS = ("pendulum_swingup", "cartpole_swingup", "acrobot_obstacle",
                       "point_disc")
#: Start kinds per program (default: the program's sampler only).
START_KINDS = {"acrobot_obstacle": ("draw", "guess")}
_STATUS_CHARS = 160


def parse_options(pairs: Sequence[str]) -> Dict[str, object]:
    """``["max_steps=500", "method=Q"]`` -> ``{"max_steps": 500, "method": "Q"}``.

    Values are Python literals where they parse (ints, floats, bools, None, tuples, dicts),
    then core parts written as Python (``finish=(Restore(),Reseed())``), otherwise plain
    strings. Names must be ``SvgdOptions`` fields.
    """
    fields = {f.name for f in dataclasses.fields(SvgdOptions)}
    out: Dict[str, object] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"`--option` expects key=value, got {pair!r}")
        if key not in fields:
            raise ValueError(f"`--option {key}`: not an SvgdOptions field; known: "
                             f"{sorted(fields)}")
        if key in ("num_particles", "alpha", "seed"):
            raise ValueError(f"`--option {key}` is set by the bench itself (n, the program's "
                             "alpha, seed 0)")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = _part(raw)
        out[key] = value
    return out


def _part(text: str):
    """A core part written as Python (``(Restore(), Reseed())``, ``StationarityTest(1e-3)``,
    ``RECIPES['Q'].replace(...)``), or the text itself when it is a plain name."""
    from drake_svgd.stein import finish, kernels, methods, preconditioners, step_size, stopping
    namespace = {"RECIPES": methods.RECIPES, "Recipe": methods.Recipe}
    for module in (finish, kernels, preconditioners, step_size, stopping):
        namespace.update({name: getattr(module, name) for name in module.__all__})
    try:
        return eval(text, {"__builtins__": {}}, namespace)  # noqa: S307  the user's CLI text
    except (NameError, SyntaxError):
        return text


def _summary(program: DrakeProgram, X: np.ndarray) -> Dict[str, object]:
    feasible = multistart.program_feasible(program.prog, X, TOLERANCE)
    costs = multistart.program_costs(program.prog, X[feasible]) if feasible.any() else []
    return {"feasible": int(feasible.sum()),
            "distinct": multistart.count_distinct(X[feasible], program.distinct_tolerance),
            "mean_cost": float(np.mean(costs)) if feasible.any() else None,
            "median_cost": float(np.median(costs)) if feasible.any() else None}


def draw_starts(program: DrakeProgram, n: int, kind: str, seed: int = 0) -> np.ndarray:
    """``n`` starts of ``kind``: ``"draw"`` the program's sampler, ``"guess"`` a Gaussian
    of std 1 around the program's initial guess (0 where unset), reflected into the box
    (what ``SvgdSolver`` draws from a vector ``initial_guess``)."""
    rng = np.random.default_rng(seed)
    if kind == "draw":
        return program.draw_starts(n, rng)
    if kind != "guess":
        raise ValueError(f"`kind` must be 'draw' or 'guess', got {kind!r}")
    from drake_svgd.program import ProgramAdapter
    adapter = ProgramAdapter(program.prog)
    guess = np.nan_to_num(adapter.initial_guess, nan=0.0)
    return initial_particles(adapter.lower, adapter.upper, guess, n, rng, 1.0)


def snopt_evaluations(program: DrakeProgram, starts: np.ndarray) -> int:
    """SNOPT's function evaluations over all ``starts``: Drake calls a program's
    visualization callbacks at each one; the callback is added to a clone, so the program
    itself is unchanged."""
    from pydrake.solvers import SnoptSolver
    clone = program.prog.Clone()
    count = [0]

    def tick(_x):
        count[0] += 1
    clone.AddVisualizationCallback(tick, clone.decision_variables())
    solver = SnoptSolver()
    for x0 in starts:
        solver.Solve(clone, x0)
    return count[0]


def _multistart_row(program: DrakeProgram, starts: np.ndarray, solver: str,
                    repeat: int = 1, kind: str = "draw") -> Dict:
    row = {"program": program.name, "d": program.num_vars, "solver": solver.upper(),
           "n": int(starts.shape[0]), "starts": kind}
    if not multistart.available(solver):
        return {**row, "feasible": None, "distinct": None, "mean_cost": None,
                "seconds": None, "status": "not available"}
    res, row["seconds"] = best_of(lambda: multistart.solve_from_starts(
        program.prog, starts, solver, tolerance=TOLERANCE), repeat)
    row.update(_summary(program, res.solutions))
    row["status"] = f"{int(res.success.sum())}/{len(res.success)} success"
    row["converged"] = int(res.success.sum())
    if solver == "snopt" and program.name in TRAJECTORY_PROGRAMS:
        row["function_evaluations"] = snopt_evaluations(program, starts)
    return row


def _svgd_row(program: DrakeProgram, starts: np.ndarray,
              extra: Mapping[str, object], repeat: int = 1, kind: str = "draw") -> Dict:
    n = int(starts.shape[0])
    label = "SVGD default" if not extra else "SVGD " + ",".join(
        f"{k}={v}" for k, v in extra.items())
    row = {"program": program.name, "d": program.num_vars, "solver": label, "n": n,
           "starts": kind, "options": {k: repr(v) for k, v in extra.items()}}
    t = time.perf_counter()
    try:
        options = SvgdOptions(num_particles=n, alpha=program.alpha, seed=0, **extra)

        def solve():
            return SvgdSolver().Solve(program.prog, initial_guess=starts.copy(),
                                      solver_options=options)
        result, row["seconds"] = best_of(solve, repeat)
        if program.name in TRAJECTORY_PROGRAMS:
            # One more run with timers around the library's parts (the same particles:
            # the run is deterministic from its starts and seed).
            _, row["split"] = phase_split(solve)
    except Exception as exc:  # noqa: BLE001  a crash is a row of the comparison
        row.update({"feasible": None, "distinct": None, "mean_cost": None,
                    "seconds": time.perf_counter() - t,
                    "status": f"{type(exc).__name__}: {exc}"[:_STATUS_CHARS]})
        return row
    row.update(_summary(program, np.asarray(result.particles, float)))
    row["status"] = f"{result.status.value}, {result.num_gradient_steps} steps"
    row["converged"] = bool(result.is_success())
    row["steps"] = int(result.num_gradient_steps)
    row["own_feasible"] = int(np.sum(result.feasible))
    return row


def run(programs: Sequence[str], sizes: Optional[Sequence[int]],
        extra: Optional[Mapping] = None,
        skip_default: bool = False, full: bool = False, seed: int = 0,
        solvers: Sequence[str] = ("snopt", "ipopt"), log=print, repeat: int = 1) -> List[Dict]:
    """Rows of the comparison, one per (program, n, solver); see the module docstring."""
    unknown = sorted(set(programs) - set(BUILDERS))
    if unknown:
        raise ValueError(f"unknown program(s) {unknown}; known: {list(BUILDERS)}")
    extra = dict(extra or {})
    variants = ([] if skip_default else [{}]) + ([extra] if extra else [])
    if not variants:
        raise ValueError("`skip_default` leaves no SVGD row: give extra options too")
    if not (isinstance(repeat, int) and repeat >= 1):
        raise ValueError(f"`repeat` must be a positive int, got {repeat!r}")
    rows = []
    for name in programs:
        program = BUILDERS[name]()
        base = list(sizes) if sizes is not None else list(PROGRAM_SIZES.get(name, QUICK_SIZES))
        program_sizes = base + (list(FULL_SIZES.get(name, ())) if full else [])
        for n in program_sizes:
            for kind in START_KINDS.get(name, ("draw",)):
                starts = draw_starts(program, n, kind, seed)
                for solver in solvers:
                    rows.append(_multistart_row(program, starts, solver, repeat, kind))
                    log(_line(rows[-1]))
                for variant in variants:
                    rows.append(_svgd_row(program, starts, variant, repeat, kind))
                    log(_line(rows[-1]))
    return rows


def ratio_rows(rows: Sequence[Dict]) -> List[Dict]:
    """Per (program, starts, n) and SVGD row: the walls, SVGD's over SNOPT's and IPOPT's,
    SVGD's feasible count and whether it converged, the median costs."""
    out = []
    for r in rows:
        if not str(r["solver"]).startswith("SVGD") or r.get("seconds") is None:
            continue
        same = {o["solver"]: o for o in rows
                if (o["program"], o["n"], o.get("starts")) == (r["program"], r["n"],
                                                                r.get("starts"))}
        entry = {"program": r["program"], "starts": r.get("starts", "draw"), "n": r["n"],
                 "solver": r["solver"], "seconds": r["seconds"],
                 "feasible": r["feasible"], "converged": r.get("converged"),
                 "median_cost": r.get("median_cost"), "steps": r.get("steps")}
        for peer in ("SNOPT", "IPOPT"):
            o = same.get(peer)
            seconds = None if o is None else o.get("seconds")
            entry[peer.lower() + "_seconds"] = seconds
            entry["over_" + peer.lower()] = (r["seconds"] / seconds if seconds else None)
            entry[peer.lower() + "_feasible"] = None if o is None else o.get("feasible")
        entry["snopt_median_cost"] = (same["SNOPT"].get("median_cost") if "SNOPT" in same
                                      else None)
        out.append(entry)
    return out


def ratio_table(rows: Sequence[Dict]) -> str:
    """Markdown: the trajectory table (walls, ratios, feasible, converged)."""
    lines = ["| program | starts | n | SNOPT s | IPOPT s | SVGD s | SVGD / SNOPT | SVGD / IPOPT "
             "| feasible (SVGD / SNOPT) | converged | steps | median cost (SVGD / SNOPT) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    for e in ratio_rows(rows):
        lines.append(
            f"| {e['program']} | {e['starts']} | {e['n']} | {_fmt(e['snopt_seconds'], '.2f')} "
            f"| {_fmt(e['ipopt_seconds'], '.2f')} | {e['seconds']:.2f} "
            f"| {_fmt(e['over_snopt'], '.1f')}x | {_fmt(e['over_ipopt'], '.1f')}x "
            f"| {_fmt(e['feasible'])}/{e['n']} / {_fmt(e['snopt_feasible'])}/{e['n']} "
            f"| {'yes' if e['converged'] else 'no'} | {_fmt(e['steps'])} "
            f"| {_fmt(e['median_cost'], '.4g')} / {_fmt(e.get('snopt_median_cost'), '.4g')} |")
    return "\n".join(lines)


def split_tables(rows: Sequence[Dict]) -> str:
    """The phase split of every SVGD row that has one, with SNOPT's evaluation count."""
    out = []
    for r in rows:
        if "split" not in r:
            continue
        snopt = next((o for o in rows if o["solver"] == "SNOPT" and (
            o["program"], o["n"], o.get("starts")) == (r["program"], r["n"], r.get("starts"))),
            None)
        head = (f"{r['program']}, {r.get('starts', 'draw')} starts, n = {r['n']}, "
                f"{r['solver']}: {r.get('steps')} steps")
        if snopt is not None and snopt.get("function_evaluations"):
            evals = snopt["function_evaluations"]
            head += (f"; SNOPT: {evals} function evaluations over {r['n']} starts "
                     f"({evals / r['n']:.0f} per start, {1e3 * snopt['seconds'] / evals:.1f} ms "
                     f"each)")
        out.append(head + "\n\n" + format_split(r["split"], r["program"]))
    return "\n\n".join(out)


def _fmt(value, spec: str = "") -> str:
    if value is None:
        return "–"
    return format(value, spec)


def _line(r: Dict) -> str:
    status = str(r["status"]).replace("|", "/").replace("\n", " ")
    starts = "" if r.get("starts", "draw") == "draw" else f" ({r['starts']} starts)"
    return (f"| {r['program']}{starts} | {r['d']} | {r['solver']} | {r['n']} "
            f"| {_fmt(r['feasible'])} "
            f"| {_fmt(r['distinct'])} | {_fmt(r['mean_cost'], '.4g')} | "
            f"{_fmt(r['seconds'], '.2f')} | {status} |")


def table(rows: Sequence[Dict]) -> str:
    """Markdown table of the rows."""
    lines = ["| program | d | solver | n | feasible @1e-6 | distinct | mean cost (feasible) "
             "| seconds | status |", "|---|---:|---|---:|---:|---:|---:|---:|---|"]
    return "\n".join(lines + [_line(r) for r in rows])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--programs", nargs="+", default=list(BUILDERS), choices=list(BUILDERS),
                    metavar="NAME", help=f"rows to run (default all): {list(BUILDERS)}")
    ap.add_argument("--n", nargs="+", type=int, default=None,
                    help=f"sizes (default {list(QUICK_SIZES)}, per program {PROGRAM_SIZES})")
    ap.add_argument("--full", action="store_true", help="add n = 50, 100 for the IK programs")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="extra SvgdOptions field for a second SVGD row (repeatable)")
    ap.add_argument("--skip-default", action="store_true",
                    help="leave out the pure-default SVGD row (needs --option)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the starts")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run each solver this many times, report the fastest")
    ap.add_argument("--solvers", nargs="*", default=["snopt", "ipopt"],
                    choices=["snopt", "ipopt"], help="multi-start peers (default both)")
    ap.add_argument("--json", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                   "results", "drake_programs.json"))
    args = ap.parse_args(argv)
    try:
        extra = parse_options(args.option)
    except ValueError as exc:
        ap.error(str(exc))
    load_before = os.getloadavg()
    print(table([]), flush=True)
    rows = run(args.programs, args.n, extra, args.skip_default, args.full, args.seed,
               solvers=tuple(args.solvers), log=lambda line: print(line, flush=True),
               repeat=args.repeat)
    load_after = os.getloadavg()
    print(f"\n{table(rows)}\n")
    splits = split_tables(rows)
    if splits:
        print(splits + "\n")
    print(ratio_table(rows) + "\n")
    print(f"1-min load {load_before[0]:.1f} before, {load_after[0]:.1f} after, "
          f"{os.cpu_count()} CPUs")
    if args.json:
        write_json(args.json, {"tolerance": TOLERANCE, "seed": args.seed, "sizes": args.n,
                               "repeat": args.repeat, "full": args.full,
                               "extra_options": {k: repr(v) for k, v in extra.items()},
                               "load_before": load_before, "load_after": load_after,
                               "rows": rows, "ratios": ratio_rows(rows)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
