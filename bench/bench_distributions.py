#!/usr/bin/env python
"""Distributions you can trust: the default solver against targets with exact samplers.

For each target of ``drake_svgd.problems.exact_targets`` (Gaussian N(0, I) in several
dimensions, the half-line exponential, a polytope-truncated and a plane-restricted Gaussian,
von Mises on a circle and on a half circle), run

    SvgdSolver().Solve(prog, solver_options=SvgdOptions(num_particles=n, alpha=alpha, seed=0))

with the defaults (``--option key=value``, repeatable, tries another recipe) and score the
particles against the exact law:

* ``var ratio``: mean over coordinates of the particles' variance / the exact variance
  (1 is right, < 1 collapsed);
* ``mean err``: RMS over coordinates of the mean's error in exact standard deviations
  (an i.i.d. set has about 1/sqrt(n));
* ``on bound``: fraction of particles within ``BOUND_TOLERANCE`` of a box face or with an
  inequality row above -``BOUND_TOLERANCE`` (the exact law puts no mass there);
* ``EMD`` to ``--references`` independent exact sets of the same size (mean), and the
  noise floor (mean EMD between those exact sets): an exact sampler scores about the floor;
* the trust measure (``drake_svgd.stein.discrepancy``): KSD ratio to an i.i.d. sample's
  (about 1 for i.i.d. quality) and its bootstrap p-value; ``trusted`` when p >= 0.01;
* the cheap verdict from exact moves (``result.trust_summary()``,
  ``drake_svgd.stein.discrepancy.move_trust``): free after the default's Metropolis finish,
  20 moves otherwise; ``moves ok`` its verdict, ``drift`` the larger of its mean and spread
  drifts in standard errors (limit 4), ``jump`` its smallest jump ratio;
* the result's status and wall time.

An ``exact`` row under each target scores one exact set the same way (what a perfect
sampler gets), and ``--null-sets`` further exact sets give the trust measure's false-alarm
count (1 % expected).

Then two more tables (``bench/modes_and_stiffness.py``): the share of each mode against its
exact mass on the double wells, the 10 : 3 : 1 mixture, the hyperbola's arcs and the
acrobot's elbow branches (n = 300, ``--mode-seeds`` seeds), beside BlackJAX's adaptive
tempered SMC and SVGD where JAX can write the target, with the time to the mass target;
and each eigen-direction's variance on the Gaussians on linear equalities (condition 1e2
and 1e4, d = 20; d = 100 with ``--full``) beside exact draws of the same size.

Usage::

    python bench/bench_distributions.py [--n 100] [--dims 2 10] [--full]
                                        [--option max_steps=2000 --option method=p]
                                        [--mode-seeds 5] [--stiff-seeds 2] [--no-peers]
                                        [--json bench/results/distributions.json]
"""
from __future__ import annotations

import argparse
import ast
import os
import sys
import time
from typing import Callable, Dict, List

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from modes_and_stiffness import mode_markdown, mode_rows, stiff_markdown, stiff_rows  # noqa: E402,I001
from reporting import machine, write_json  # noqa: E402

from drake_svgd import SvgdOptions, SvgdSolver  # noqa: E402
from drake_svgd.diagnostics import mean_emd, noise_floor  # noqa: E402
from drake_svgd.problems.exact_targets import exact_targets, moment_scores  # noqa: E402
from drake_svgd.program import ProgramAdapter  # noqa: E402
from drake_svgd.stein.discrepancy import problem_stein_discrepancy  # noqa: E402
from drake_svgd.stein.finish import Reseed, Restore  # noqa: E402

BOUND_TOLERANCE = 1e-6

# --- Optional peers -----------------------------------------------------------------------
# Other samplers on the same targets (e.g. BlackJAX, robotic) go here: name -> a function
# run(target, n, seed) -> particles (n, d). Each adds one row per target, scored the same
# way (its "status" is "peer"). Empty until those are installed and wanted.
PEERS: Dict[str, Callable] = {}
# -------------------------------------------------------------------------------------------


def parse_options(pairs: List[str]) -> dict:
    """``["max_steps=2000", "method=p"]`` -> ``{"max_steps": 2000, "method": "p"}``."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"`--option` must be key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        try:
            out[key.strip()] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key.strip()] = value
    return out


def fraction_on_bound(adapter: ProgramAdapter, X: np.ndarray) -> float:
    ev = adapter.evaluate(X, gradients=False)
    near = np.zeros(X.shape[0], bool)
    if ev.inequalities.shape[1]:
        near |= np.any(ev.inequalities > -BOUND_TOLERANCE, axis=1)
    near |= np.any(np.abs(X - adapter.lower) <= BOUND_TOLERANCE, axis=1)
    near |= np.any(np.abs(X - adapter.upper) <= BOUND_TOLERANCE, axis=1)
    return float(near.mean())


def score(target, prog, X: np.ndarray, num_references: int, seed: int) -> dict:
    """Moments, face fraction, EMD (+ floor) and the trust measure of particles X."""
    rng = np.random.default_rng(seed + 1)
    references = [target.sample(X.shape[0], rng) for _ in range(num_references)]
    adapter = ProgramAdapter(prog)
    t = time.perf_counter()
    trust = problem_stein_discrepancy(adapter, X, target.alpha)
    trust_s = time.perf_counter() - t
    return {**moment_scores(target, X),
            "on_bound": fraction_on_bound(adapter, X),
            "emd": mean_emd(X, references), "emd_floor": noise_floor(references),
            "ksd": trust.ksd, "ksd_ratio": trust.ratio, "ksd_p_value": trust.p_value,
            "trusted": trust.trusted, "trust_seconds": trust_s}


def run_target(target, n: int, options: dict, num_references: int, seed: int = 0) -> dict:
    prog, x = target.build()
    solver_options = SvgdOptions(num_particles=n, alpha=target.alpha, seed=seed, **options)
    t = time.perf_counter()
    result = SvgdSolver().Solve(prog, solver_options=solver_options)
    wall = time.perf_counter() - t
    X = result.GetParticles(x)
    row = {"target": target.label, "method": "svgd", "d": target.num_vars, "n": n,
           "status": result.status.name, "steps": int(result.num_gradient_steps),
           "wall_s": wall}
    row.update(score(target, prog, X, num_references, seed))
    t = time.perf_counter()
    moves = result.trust_summary()
    row.update({"moves_trusted": bool(moves.trusted),
                "moves_drift": max(moves.mean_drift, moves.spread_drift),
                "moves_jump": float(np.min(moves.jump_ratio, initial=np.inf)),
                "moves_effective_size": moves.effective_size,
                "moves_acceptance": moves.acceptance,
                "moves_never_moved": moves.never_moved,
                "moves_reasons": list(moves.reasons),
                "moves_seconds": time.perf_counter() - t})
    return row


def run_peer(name: str, run: Callable, target, n: int, num_references: int,
             seed: int = 0) -> dict:
    prog, _ = target.build()
    t = time.perf_counter()
    X = np.asarray(run(target, n, seed), float)
    wall = time.perf_counter() - t
    row = {"target": target.label, "method": name, "d": target.num_vars, "n": n,
           "status": "peer", "steps": 0, "wall_s": wall}
    row.update(score(target, prog, X, num_references, seed))
    return row


def exact_row(target, n: int, num_references: int, num_null_sets: int,
              seed: int = 0) -> dict:
    """The same scores for one exact set (what a perfect sampler gets), and the fraction of
    ``num_null_sets`` further exact sets the trust measure flags (its false-alarm rate,
    1 % by design)."""
    prog, _ = target.build()
    rng = np.random.default_rng(seed + 100)
    X = target.sample(n, rng)
    row = {"target": target.label, "method": "exact", "d": target.num_vars, "n": n,
           "status": "-", "steps": 0, "wall_s": 0.0}
    row.update(score(target, prog, X, num_references, seed))
    adapter = ProgramAdapter(prog)
    flags = [not problem_stein_discrepancy(adapter, target.sample(n, rng), target.alpha).trusted
             for _ in range(num_null_sets)]
    row["null_sets"] = num_null_sets
    row["null_flagged"] = int(np.sum(flags))
    return row


def markdown(rows: List[dict]) -> str:
    lines = ["| target | method | d | n | var ratio | mean err | on bound | EMD | EMD floor "
             "| KSD ratio | KSD p | trusted | moves ok | drift | jump | status | steps "
             "| wall s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---:|---:|---|---:"
             "|---:|"]
    for r in rows:
        moves = ("-", "-", "-") if "moves_trusted" not in r else (
            "yes" if r["moves_trusted"] else "NO", f"{r['moves_drift']:.1f}",
            f"{r['moves_jump']:.2f}")
        lines.append(
            f"| {r['target']} | {r['method']} | {r['d']} | {r['n']} | {r['variance_ratio']:.2f} "
            f"| {r['mean_error']:.3f} | {r['on_bound']:.2f} | {r['emd']:.3f} "
            f"| {r['emd_floor']:.3f} | {r['ksd_ratio']:.2f} | {r['ksd_p_value']:.3f} "
            f"| {'yes' if r['trusted'] else 'NO'} | {moves[0]} | {moves[1]} | {moves[2]} "
            f"| {r['status']} | {r['steps']} | {r['wall_s']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="particles per run")
    ap.add_argument("--dims", type=int, nargs="+", default=None,
                    help="dimensions of the Gaussian target (default 2 10; --full: 2 10 100)")
    ap.add_argument("--full", action="store_true", help="adds the d = 100 Gaussian")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="an SvgdOptions field for every run (repeatable)")
    ap.add_argument("--svgd-phase", action="store_true",
                    help="the default without its Metropolis finish "
                         "(finish=(Restore(), Reseed())): what the SVGD phase alone gives")
    ap.add_argument("--references", type=int, default=3,
                    help="independent exact sets for the EMD and its noise floor")
    ap.add_argument("--null-sets", type=int, default=20,
                    help="further exact sets per target for the trust measure's false alarms")
    ap.add_argument("--no-exact-rows", action="store_true",
                    help="leave out the exact-sample sanity rows")
    ap.add_argument("--mode-seeds", type=int, default=5,
                    help="seeds of the mode-weight rows (n = 300 each)")
    ap.add_argument("--stiff-seeds", type=int, default=2,
                    help="seeds of the stiff rows (n = 200 each; d = 100 with --full)")
    ap.add_argument("--no-modes", action="store_true",
                    help="leave out the mode-weight and stiff tables")
    ap.add_argument("--no-peers", action="store_true",
                    help="the mode-weight table without BlackJAX")
    ap.add_argument("--json", default=os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "results", "distributions.json"))
    args = ap.parse_args(argv)
    options = parse_options(args.option)
    if args.svgd_phase:
        options["finish"] = (Restore(), Reseed())
    SvgdOptions(**options)   # bad option names or values fail here, before any run
    dims = args.dims or ([2, 10, 100] if args.full else [2, 10])

    rows = []
    for target in exact_targets(gaussian_dims=dims):
        print(f"{target.label}: solving n = {args.n} ...", file=sys.stderr, flush=True)
        rows.append(run_target(target, args.n, options, args.references))
        for name, run in PEERS.items():
            rows.append(run_peer(name, run, target, args.n, args.references))
        if not args.no_exact_rows:
            rows.append(exact_row(target, args.n, args.references, args.null_sets))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nDefault SVGD vs exact samplers (options: {options or 'defaults'}; seed 0; "
          f"1-min load {load:.1f} on {os.cpu_count()} CPUs)\n")
    print(markdown(rows))
    svgd = [r for r in rows if r["method"] == "svgd"]
    print(f"\ntrusted (KSD bootstrap p >= 0.01): {sum(r['trusted'] for r in svgd)} of "
          f"{len(svgd)} SVGD rows; exact rows: "
          f"{sum(r['trusted'] for r in rows if r['method'] == 'exact')} of "
          f"{sum(r['method'] == 'exact' for r in rows)}")
    print(f"trusted by the moves (result.trust_summary()): "
          f"{sum(r['moves_trusted'] for r in svgd)} of {len(svgd)} SVGD rows")
    nulls = [r for r in rows if r["method"] == "exact"]
    if nulls:
        print("exact sets flagged (false alarms, 1 % expected): " + ", ".join(
            f"{r['target']} {r['null_flagged']}/{r['null_sets']}" for r in nulls))
    out = {"n": args.n, "dims": dims, "options": {k: repr(v) for k, v in options.items()},
           "references": args.references, **machine(), "rows": rows}
    if not args.no_modes:
        def say(text):
            print(text, file=sys.stderr, flush=True)
        modes = mode_rows(300, args.mode_seeds, peers=not args.no_peers, log=say)
        print(f"\nMode weights: the default (n = 300, {args.mode_seeds} seeds) against exact "
              "masses, beside BlackJAX; error = mean share minus mass over one run's "
              "binomial standard error\n")
        print(mode_markdown(modes))
        stiff = stiff_rows(200, args.stiff_seeds, dims=(20, 100) if args.full else (20,),
                           log=say)
        print(f"\nStiff directions: Gaussians on five linear equalities (n = 200, "
              f"{args.stiff_seeds} seeds pooled; in brackets the same for exact draws)\n")
        print(stiff_markdown(stiff))
        out.update({"modes": modes, "stiff": stiff})
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
