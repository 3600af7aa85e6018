"""The benchmark suite: ``python -m bench [--full] [--only NAME ...] [--report]`` from the root.

Runs every benchmark (quick sizes by default, ``--full`` for the large ones), each printing
its own table and writing its JSON under ``bench/results/``; then prints one markdown table
of the headline ratios (every ratio measured within one run, against a baseline timed in
the same run) and writes ``bench/results/suite.json``. Plots: ``bench/results/scaling.png``.
``--report`` runs nothing and rewrites the generated tables of ``docs/measurements.md`` from
those JSON files (``bench/report.py``).

Quick: Stein step at n = 2000 (vs naive numpy and the fused limit), the scaling grid up to
n = 2000, the adapter vs per-particle ``prog.EvalBinding``, scale-out over 2 workers
(process pool and Dask), SNOPT multi-start vs SVGD on the 2D program (N = 300), the default
solver on targets with exact samplers (``bench_distributions``: moments, EMD, the KSD trust
measure), what Metropolis moves after SVGD buy on three of them (``bench_exactness``), and
the peak memory of a Solve with 1000 constraint rows (``bench_memory``, n = 50; 200 with
``--full``).
``--full`` adds n = 5000 and 10000 to the grid, N = 2000 and the arm program to the
multi-start comparison, the d = 100 Gaussian to the distributions bench, larger scale-out
runs, and the experiments' own benchmarks (``bench_trajectory``, ``bench_arm_ik``,
``bench_pose_estimation``).
The Drake program suite (``bench_drake_programs``: SVGD's default vs SNOPT/IPOPT
multi-start, about 2 minutes at n = 20; with ``--full`` n = 50 and 100 for IK too and each
solver's fastest of 3 runs, about 6 minutes) runs with ``--full`` or ``--only drake_programs``.
Time to quality (``bench_time_to_quality``: the default beside BlackJAX SVGD, rai's
``NLP_Sampler`` and SNOPT multi-start on a circle, a sphere and the paper's disk, n = 300;
the peers come with ``pip install -e .[bench]``) runs with ``--full`` or
``--only time_to_quality``; its plot is ``bench/results/time_to_quality.png``.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from typing import Callable, Dict, List

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))


def _json(name: str) -> str:
    return os.path.join(RESULTS, f"{name}.json")


def _plan(full: bool) -> Dict[str, List[str]]:
    """Arguments of each benchmark's ``main``."""
    plan = {
        "stein_step": ["--sizes", "2000", "--dims", "2", "7", "--repeats",
                       "7" if full else "5", "--json", _json("stein_step")],
        "overhead": ["--sizes", "20", "50", "300", "2000", "--dims", "2", "7", "--repeats",
                     "9" if full else "5", "--json", _json("overhead")],
        "scaling": (["--sizes", *map(str, (10, 100, 1000, 2000, 5000, 10000)),
                     "--eager-max-n", "5000"] if full else [])
        + ["--json", _json("scaling"), "--plot", os.path.join(RESULTS, "scaling.png")],
        "adapter": ["--n", "2000", "--repeats", "5" if full else "3", "--json",
                    _json("adapter")],
        "parallel": (["--arm-n", "100", "--steps", "10", "--repeats", "3"] if full
                     else ["--arm-n", "60", "--python-n", "1000", "--steps", "8",
                           "--repeats", "3"]) + ["--json", _json("parallel")],
        "multistart": (["--n", "2000", "--arm"] if full else ["--n", "300"])
        + ["--json", _json("multistart")],
        "drake_programs": (["--full", "--repeat", "3"] if full else [])
        + ["--json", _json("drake_programs")],
        "distributions": (["--full"] if full else []) + ["--json", _json("distributions")],
        "time_to_quality": ["--json", _json("time_to_quality"),
                            "--plot", os.path.join(RESULTS, "time_to_quality.png")],
        "exactness": ["--json", _json("exactness")],
        "memory": (["--n", "200"] if full else ["--n", "50"]) + ["--json", _json("memory")],
        "toy_2d": ["--n", "2000" if full else "300", "--json", _json("toy_2d")],
        "binding_profile": ["--repeats", "7" if full else "3", "--json",
                            _json("binding_profile")],
    }
    if full:
        plan["trajectory"] = ["--json", _json("trajectory")]
        plan["arm_ik"] = ["--json", _json("arm_ik")]
        plan["pose_estimation"] = ["--json", _json("pose_estimation")]
    return plan


#: Benchmarks that the quick suite runs only when named with ``--only`` (they take minutes).
ON_REQUEST_WHEN_QUICK = ("drake_programs", "time_to_quality", "toy_2d")


def _load(name: str):
    path = _json(name)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def headline_rows(ran: List[str]) -> List[Dict[str, str]]:
    """One row per headline ratio, read back from the JSON the benchmarks just wrote."""
    rows = []

    def add(bench, what, ratio, baseline):
        rows.append({"benchmark": bench, "what": what, "ratio": ratio, "baseline": baseline})

    b = _load("binding_profile") if "binding_profile" in ran else None
    for r in (b or {}).get("results", []):
        top = r["rows"][0] if r["rows"] else None
        if top is not None:
            add("binding_profile", f"{r['program']}, n = {r['n']}: the largest binding group",
                f"{top['evaluator']} ({top['path']}, {top['count']} bindings) "
                f"{100 * top['share_of_evaluation']:.0f} % of one evaluation",
                f"one default step = {r['evaluations_per_step']:.1f} evaluations")
    s = _load("stein_step") if "stein_step" in ran else None
    for r in (s or {}).get("results", []):
        tag = f"one Stein step, n = {r['n']}, d = {r['d']}"
        add("stein_step", tag, f"{r['speedup']:.1f}x faster (float32: {r['speedup_f32']:.1f}x)",
            "straightforward numpy step ((n, n, d) tensor, np.median)")
        add("stein_step", tag, f"{r['vs_fused_limit']:.2f}x the time "
            f"(float32: {r['f32_vs_fused_limit']:.2f}x)",
            "fused limit (exp of each pair once + the two products, exponents precomputed)")
        add("stein_step", tag, f"eager / fused time {r['fused_vs_eager']:.2f}x",
            "eager kernel (K stored, then K @ G)")
    sc = _load("scaling") if "scaling" in ran else None
    if sc:
        add("scaling", "time exponent in n (n >= 1000)", ", ".join(
            f"d={d}: n^{e:.2f}" for d, e in sc["exponent_in_n"].items()), "least squares fit")
        big = max(sc["rows"], key=lambda r: (r["n"], r["d"]))
        share = big["peak_bytes"] / big["naive_tensor_bytes"]
        add("scaling", f"peak memory, n = {big['n']}, d = {big['d']}",
            f"{big['peak_bytes'] / 1e6:.1f} MB = {share:.4f}x",
            f"an (n, n, d) tensor ({big['naive_tensor_bytes'] / 1e6:.0f} MB)")
    ad = _load("adapter") if "adapter" in ran else None
    if ad:
        fast = [r for r in ad["results"] if r["path"] != "generic"]
        gen = [r for r in ad["results"] if r["path"] == "generic"]
        if fast:
            add("adapter", f"fast paths at n = {ad['n']} ({len(fast)} binding types)",
                f"{min(r['speedup'] for r in fast):.0f}-{max(r['speedup'] for r in fast):.0f}x "
                "faster", "per-particle prog.EvalBinding(AutoDiff) loop")
        if gen:
            ratios = [r["ratio_vs_bare_eval"] for r in gen]
            add("adapter", "generic (AutoDiff) path",
                f"{min(ratios):.2f}-{max(ratios):.2f}x the time",
                "bare evaluator().Eval(InitializeAutoDiff(z)) loop")
    pa = _load("parallel") if "parallel" in ran else None
    for name, c in (pa or {}).get("cases", {}).items():
        for ex in ("process pool", "dask"):
            if ex in c["evaluate_speedup"]:
                add("parallel", f"{name}: evaluate n = {c['n']} / whole solve, {ex}, "
                    f"{pa['workers']} processes",
                    f"{c['evaluate_speedup'][ex]:.2f}x / {c['solve_speedup'][ex]:.2f}x",
                    "serial (same particles: "
                    f"{c['same_particles_as_serial'][ex]})")
        for variant in ("serial, trials values only", "serial, trials with gradients"):
            if variant in c["solve_s"]:
                add("parallel", f"{name}: whole solve, default trials (auto)",
                    f"{c['solve_s'][variant] / c['solve_s']['serial']:.2f}x faster",
                    variant.replace("serial, ", "trials forced to "))
    ms = _load("multistart") if "multistart" in ran else None
    for name in ("toy2d", "arm"):
        c = (ms or {}).get(name)
        if not c or "snopt" not in c:
            continue
        what = f"{name}, N = {c['n']}"
        if "svgd_time_over_snopt" in c:
            add("multistart", what + ": time to N feasible",
                f"SVGD {c['svgd_time_over_snopt']:.1f}x the time (feasible: SVGD "
                f"{c['svgd']['feasible']}, SNOPT {c['snopt']['feasible']} of {c['n']})",
                "SNOPT multi-start")
        if c.get("snopt_emd_over_svgd") is not None:
            add("multistart", what + ": EMD to the exact distribution",
                f"SVGD {c['svgd']['emd'] / c['noise_floor']:.2f}x the noise floor, SNOPT "
                f"{c['snopt']['emd'] / c['noise_floor']:.2f}x "
                f"({c['snopt_emd_over_svgd']:.1f}x SVGD's)",
                f"noise floor {c['noise_floor']:.3f}")
    dp = _load("drake_programs") if "drake_programs" in ran else None
    if dp:
        by = {}
        for r in dp["rows"]:
            if r["solver"] in ("SNOPT", "IPOPT", "SVGD default"):
                by.setdefault(r["solver"], []).append(r["feasible"] == r["n"])
        if "SVGD default" in by:
            add("drake_programs", "(program, n) cells with all n answers feasible @1e-6",
                ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in by.items()),
                "SNOPT / IPOPT multi-start from the same starts")
    tq = _load("time_to_quality") if "time_to_quality" in ran else None
    if tq:
        by = {}
        for r in tq["rows"]:
            if r["status"] == "ran":
                by.setdefault(r["problem"], []).append(r)

        def seconds(r):
            s = r.get("seconds_to_quality")
            return "never" if s is None else f"{s:.2f} s"
        for problem, runs in by.items():
            svgd = [r for r in runs if r["tool"] == "drake_svgd"]
            peers = [r for r in runs if r["tool"] != "drake_svgd"
                     and r.get("seconds_to_quality") is not None]
            if not svgd:
                continue
            best = min(peers, key=lambda r: r["seconds_to_quality"]) if peers else None
            add("time_to_quality", f"{problem}, n = {tq['n']}: drake_svgd default, wall s to "
                f"EMD <= {tq['quality_factor']} x floor",
                f"{seconds(svgd[0])} (final EMD {svgd[0]['emd_over_floor']:.2f} x floor, "
                f"{svgd[0]['wall_s']:.1f} s)",
                "fastest peer there: " + ("none reached it" if best is None else
                                          f"{best['tool']} ({best['variant']}) {seconds(best)}"))
    ex = _load("exactness") if "exactness" in ran else None
    if ex:
        by = {}
        for r in ex["rows"]:
            by.setdefault(r["target"], {})[r["moves"]] = r
        for target, cells in by.items():
            if 0 not in cells or len(cells) < 2:
                continue
            k = max(cells)
            add("exactness", f"{target}, n = {ex['n']}: variance ratio after {k} "
                f"Metropolis moves", f"{cells[k]['variance_ratio']:.2f} (SVGD alone "
                f"{cells[0]['variance_ratio']:.2f}) for +{cells[k]['moves_s']:.2f} s",
                f"the default's SVGD phase ({cells[0]['svgd_s']:.1f} s)")
    return rows


def markdown(rows: List[Dict[str, str]]) -> str:
    lines = ["| benchmark | what | ratio (same run) | baseline |", "|---|---|---|---|"]
    lines += [f"| {r['benchmark']} | {r['what']} | {r['ratio']} | {r['baseline']} |"
              for r in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="large sizes and experiment benches")
    ap.add_argument("--only", nargs="+", default=None, help="run only these benchmarks")
    ap.add_argument("--report", action="store_true",
                    help="run nothing; rewrite docs/measurements.md's generated tables from "
                         "bench/results/*.json")
    args = ap.parse_args(argv)
    if args.report:
        from report import write
        print(f"wrote {write()}")
        return 0
    os.makedirs(RESULTS, exist_ok=True)
    plan = _plan(args.full)
    if args.only:
        unknown = sorted(set(args.only) - set(plan))
        if unknown:
            ap.error(f"unknown benchmark(s) {unknown}; known: {sorted(plan)}")
        plan = {k: v for k, v in plan.items() if k in args.only}
    elif not args.full:
        plan = {k: v for k, v in plan.items() if k not in ON_REQUEST_WHEN_QUICK}
    ran, failed, seconds = [], {}, {}
    load_before = os.getloadavg()
    for name, bench_args in plan.items():
        print(f"\n## {name}\n", flush=True)
        module = importlib.import_module(f"bench_{name}")
        main_fn: Callable = module.main
        t = time.perf_counter()
        try:
            code = main_fn(bench_args)
        except Exception as exc:  # noqa: BLE001  one failing benchmark must not hide the rest
            code = f"{type(exc).__name__}: {exc}"
        seconds[name] = time.perf_counter() - t
        if code not in (0, None):
            failed[name] = code
        ran.append(name)
    rows = headline_rows(ran)
    load_after = os.getloadavg()
    print(f"\n## Summary ({'full' if args.full else 'quick'}; 1-min load {load_before[0]:.1f} "
          f"before, {load_after[0]:.1f} after, {os.cpu_count()} CPUs)\n")
    print(markdown(rows))
    print("\nseconds per benchmark: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()))
    if failed:
        print(f"FAILED: {failed}")
    with open(_json("suite"), "w") as f:
        json.dump({"full": args.full, "ran": ran, "failed": {k: str(v) for k, v in
                                                             failed.items()},
                   "seconds": seconds, "load_before": load_before, "load_after": load_after,
                   "headline": rows}, f, indent=2)
    print(f"wrote {_json('suite')}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
