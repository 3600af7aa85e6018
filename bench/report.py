"""``python -m bench --report``: rewrite the generated part of ``docs/measurements.md``.

Reads the JSON every benchmark wrote under ``bench/results/`` and renders each with the
benchmark's own table function, between the markers ``<!-- bench-report:start -->`` and
``<!-- bench-report:end -->``; the hand-written text around them stays as it is. A benchmark
whose JSON is missing is listed as not run, so an old table never passes for a new one.
"""
from __future__ import annotations

import datetime as _dt
import importlib
import json
import os
from typing import Callable, Dict, List, Optional

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
DOC = os.path.join(os.path.dirname(HERE), "docs", "measurements.md")
START, END = "<!-- bench-report:start -->", "<!-- bench-report:end -->"


def _load(name: str) -> Optional[dict]:
    path = os.path.join(RESULTS, f"{name}.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        data = json.load(f)
    data["_written"] = _dt.datetime.fromtimestamp(
        os.path.getmtime(path), _dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return data


def _fn(module: str, name: str) -> Callable:
    return getattr(importlib.import_module(module), name)


def _toy_2d(d: dict) -> str:
    job = d.get("job")
    if not job:
        return "(the step split only: run without --skip-job for the job's table)"
    lines = [f"{job['num_particles']} particles, alpha = {job['alpha']}, noise floor "
             f"{job['noise_floor']:.3f}, {job['wall_time']:.1f} s wall", "",
             "| method | formulation | EMD | EMD / floor | paper EMD | feasible @1e-6 "
             "| gradient steps | seconds | status |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in job["rows"]:
        paper = "-" if r["paper_emd"] is None else f"{r['paper_emd']:.3f}"
        lines.append(f"| {r['method']} | {r['formulation']} | {r['emd']:.3f} "
                     f"| {r['emd_over_floor']:.2f} | {paper} | {r['feasible_fraction']:.3f} "
                     f"| {r['gradient_steps']} | {r['wall_time']:.1f} | {r['status']} |")
    return "\n".join(lines)


def _distributions(d: dict) -> str:
    parts = [_fn("bench_distributions", "markdown")(d["rows"])]
    if d.get("modes"):
        parts += ["Mode weights (n = 300; error in one run's binomial standard errors):",
                  _fn("modes_and_stiffness", "mode_markdown")(d["modes"])]
    if d.get("stiff"):
        parts += ["Stiff directions (Gaussians on linear equalities; exact draws in brackets):",
                  _fn("modes_and_stiffness", "stiff_markdown")(d["stiff"])]
    return "\n\n".join(parts)


#: name -> (command that writes the JSON, renderer of the loaded JSON)
SECTIONS: Dict[str, tuple] = {
    "toy_2d": ("python -m bench --only toy_2d", _toy_2d),
    "distributions": ("python -m bench --only distributions", _distributions),
    "drake_programs": ("python -m bench --only drake_programs",
                       lambda d: _fn("bench_drake_programs", "table")(d["rows"])),
    "time_to_quality": ("python -m bench --only time_to_quality",
                        lambda d: _fn("bench_time_to_quality", "markdown")(d["rows"])),
    "exactness": ("python -m bench --only exactness",
                  lambda d: _fn("bench_exactness", "markdown")(d["rows"])),
    "multistart": ("python -m bench --only multistart",
                   lambda d: _fn("bench_multistart", "table")(d)),
    "scaling": ("python -m bench --only scaling", lambda d: _fn("bench_scaling", "table")(d)),
    "parallel": ("python -m bench --only parallel",
                 lambda d: _fn("bench_parallel", "table")(d)),
    "binding_profile": ("python -m bench --only binding_profile",
                        lambda d: _fn("bench_binding_profile", "markdown")(d["results"])),
}


def render(names: Optional[List[str]] = None) -> str:
    """The generated block: one section per benchmark, newest JSON first-hand."""
    out = [START, "", "## Generated from `bench/results/` (`python -m bench --report`)", ""]
    for name, (command, draw) in SECTIONS.items():
        if names and name not in names:
            continue
        data = _load(name)
        out.append(f"### {name}: `{command}`")
        out.append("")
        if data is None:
            out += ["not run on this checkout (no `bench/results/%s.json`)." % name, ""]
            continue
        load = (data.get("load_after") or data.get("load_average_at_end")
                or data.get("load"))
        where = f"written {data['_written']}"
        if load:
            where += f", 1-min load at the end {load[0]:.1f}"
        out += [f"_{where}_", ""]
        try:
            out.append(draw(data))
        except (KeyError, TypeError, ValueError) as exc:
            out.append(f"(the JSON does not match this checkout's table: {exc!r})")
        out.append("")
    out.append(END)
    return "\n".join(out)


def write(doc: str = DOC) -> str:
    """Replace the generated block of ``doc`` (appended if it has none); return the path."""
    with open(doc) as f:
        text = f.read()
    block = render()
    if START in text and END in text:
        head, rest = text.split(START, 1)
        tail = rest.split(END, 1)[1]
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    with open(doc, "w") as f:
        f.write(text)
    return doc
