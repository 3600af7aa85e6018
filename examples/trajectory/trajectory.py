# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Diverse obstacle-avoiding trajectories (paper Section V-A)
#
# T free 2D waypoints between fixed start (0, 0) and goal (10, 0), cost = sum of squared
# second differences, every segment at least 0.1 away from seven circles. We sample
# p(x) ∝ exp(-α f(x)) on the feasible set with α = 1000 (our choice: the mean excess cost of
# the Gibbs density over a local optimum is about d / (2α) = 0.02, small beside the costs of
# good paths, 0.03 - 0.3) and compare with independent optimisation from the same starts.
#
# Sizes come from environment variables so the test suite can run this notebook small.

# %%
import os

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.experiments.trajectory import (
    check_trajectories,
    format_tables,
    initial_particles,
    run_trajectory,
)
from drake_svgd.problems.trajectory import make_trajectory_problem
from drake_svgd.stein.preconditioners import GaussNewton

NUM_PARTICLES = int(os.environ.get("DRAKE_SVGD_EXAMPLE_PARTICLES", "20"))
MAX_STEPS = int(os.environ.get("DRAKE_SVGD_EXAMPLE_STEPS", "2000"))
NUM_TRIALS = int(os.environ.get("DRAKE_SVGD_EXAMPLE_TRIALS", "5"))
NUM_IPOPT = int(os.environ.get("DRAKE_SVGD_EXAMPLE_IPOPT", "2"))
OUT_DIR = os.environ.get("DRAKE_SVGD_EXAMPLE_OUT", "results/trajectory_notebook")

# %% [markdown]
# ## One solve, the way a Drake user writes it
#
# The cost's Hessian is constant and badly conditioned (~3e4), and a grown penalty is stiffer
# still: plain gradient steps crawl. ``preconditioner=GaussNewton(H)`` gives every particle
# the Gauss-Newton metric of its potential (cost plus penalty), so each step is Newton-like;
# the ``"gauss_newton"`` preset stops the inner loop on a step-free stationarity test and
# grows the penalty from 0.1 to 1e10. This is ``STUDY_RULE``, the rule of the experiment's
# step-count study (Q method, augmented Lagrangian here).

# %%
problem = make_trajectory_problem(20)
X0 = initial_particles(problem, NUM_PARTICLES, seed=0, kind="perturbed")
options = SvgdOptions(alpha=1000.0, method="gauss_newton", max_steps=MAX_STEPS,
                      preconditioner=GaussNewton(problem.acceleration_hessian()))
result = SvgdSolver().Solve(problem.prog, X0, options)
print(result.summary())
waypoints = result.GetParticles(problem.waypoints)
print("waypoints", waypoints.shape, "best cost", round(result.get_optimal_cost(), 4))
print("every path passes the clearance check:", bool(check_trajectories(problem,
                                                                       result.particles).all()),
      "| homotopy classes:", problem.count_homotopy_classes(result.particles, tol=1e-6))

# %% [markdown]
# ## Two waypoints across the particles
#
# ``result.plot(variables)`` draws the pair plot of the variables named (here the x and y of
# waypoints 5 and 15; by default the program's first four variables), colour = cost.

# %%
from IPython.display import Image, display  # noqa: E402

os.makedirs(OUT_DIR, exist_ok=True)
pairs = os.path.join(OUT_DIR, "trajectory_pairs.png")
result.plot(problem.waypoints[[5, 15]], path=pairs)
display(Image(filename=pairs))

# %% [markdown]
# ## Every method from the same particles, two kinds of start, steps over seeds

# %%
report = run_trajectory(num_particles=NUM_PARTICLES, max_steps=MAX_STEPS,
                        num_trials=NUM_TRIALS, num_ipopt=NUM_IPOPT, out_dir=OUT_DIR)
print(format_tables(report))

# %% [markdown]
# ## Paths after each outer iteration (paper Fig. traj), and every method side by side
#
# Red paths fail the clearance check at 1e-6.

# %%
for name in ("outer_perturbed", "comparison_perturbed", "comparison_straight", "steps"):
    if name in report.figures:
        display(Image(filename=report.figures[name]))
