"""Command line: ``drake-svgd <experiment>``; each experiment has a quick and a full size."""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import List, Optional

__all__ = ["main"]


def _toy2d(args) -> int:
    from .experiments.toy_2d import format_table, run_toy_2d
    n = args.num_particles or (300 if args.quick else 2000)
    steps = args.max_steps or (1000 if args.quick else 2000)
    workers = args.workers or os.cpu_count() or 1
    print(f"drake-svgd toy2d: {n} particles, alpha {args.alpha:g}, <= {steps} gradient steps "
          f"per cell, EMD against {args.reference_sets} rejection sets, {workers} worker"
          f"{'s' if workers > 1 else ''}")
    start = time.perf_counter()
    report = run_toy_2d(num_particles=n, alpha=args.alpha, seed=args.seed, max_steps=steps,
                        num_reference_sets=args.reference_sets, out_dir=args.out,
                        verbose=args.verbose, workers=workers)
    print()
    print(format_table(report))
    best = min((r for r in report.rows if r.feasible_fraction == 1.0),
               key=lambda r: r.emd, default=None)
    if best is not None:
        print(f"best fully feasible: {best.method}/{best.formulation}: EMD {best.emd:.3f} = "
              f"{best.emd_over_floor:.2f}x the noise floor")
    print(f"figure: {report.figure}\ntable: {args.out}/toy_2d.md, json: {args.out}/toy_2d.json"
          f"\ntotal {time.perf_counter() - start:.0f} s")
    return 0


EXPERIMENTS = (
    ("trajectory", "trajectory", "2D trajectories around circular obstacles (paper V-A)"),
    ("ik", "arm_ik", "7-DOF arm IK as an SE(3) Gaussian with placement constraints (V-B)"),
    ("icp", "pose_estimation", "constrained Stein ICP on a rendered partial view (V-C)"),
)

#: Optional packages a command needs at run time, with the fix when they fail to import.
REQUIREMENTS = {
    "icp": (("open3d", "pip install open3d==0.20.0; on Debian/Ubuntu open3d 0.20 also needs "
                       "the system library libusb: apt-get install -y libusb-1.0-0"),),
}


def _import_requirements(command: str) -> None:
    """Import what ``command`` needs now, so a broken install fails here, saying the fix."""
    import importlib
    for package, fix in REQUIREMENTS.get(command, ()):
        try:
            importlib.import_module(package)
        except (ImportError, OSError) as exc:
            raise ImportError(f"`drake-svgd {command}` needs {package}, which failed to "
                              f"import ({exc}); fix: {fix}") from exc


def _experiment_command(command: str, module: str):
    """The experiment module's ``run_cli``, after its requirements import."""
    import importlib
    mod = importlib.import_module(f".experiments.{module}", __package__)

    def run(args) -> int:
        _import_requirements(command)
        return mod.run_cli(args)
    return mod, run


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="drake-svgd", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    toy = sub.add_parser("toy2d", help="the paper's 2D example: EMD table and figure")
    toy.add_argument("--quick", action="store_true", help="300 particles, 1000 steps per cell")
    toy.add_argument("--num-particles", type=int, default=None)
    toy.add_argument("--max-steps", type=int, default=None)
    toy.add_argument("--alpha", type=float, default=1.0)
    toy.add_argument("--seed", type=int, default=0)
    toy.add_argument("--reference-sets", type=int, default=4)
    toy.add_argument("--out", default="results/toy_2d")
    toy.add_argument("--workers", type=int, default=None,
                     help="processes running the cells (default: the number of CPUs; 1 runs "
                          "them one after another in this process)")
    toy.add_argument("--verbose", action="store_true",
                     help="a progress line per cell every few seconds")
    toy.set_defaults(func=_toy2d)
    # Each experiment module has add_arguments(parser) and run_cli(args) -> int. Only the
    # chosen command's module is imported (the listing needs none), and an ImportError in
    # it surfaces instead of hiding the command.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, module, help_text in EXPERIMENTS:
        p = sub.add_parser(name, help=help_text)
        if name == chosen:
            mod, run = _experiment_command(name, module)
            mod.add_arguments(p)
            p.set_defaults(func=run)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
