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
# # Arm IK over an SE(3) Gaussian with placement constraints (paper Sec. V-B)
#
# The iiwa14's joint angles q are sampled from p(q) ∝ exp(−α ‖log(X_WE(q)⁻¹ X_WT)‖²) on
# the placement manifold: approach axis along the target's, end-effector height fixed above
# the table, joint limits, and every link clear of the table by 2 cm. α = 10 (our choice).
#
# Sizes come from environment variables so the test suite can run this notebook small.

# %%
import os

import numpy as np

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.experiments.arm_ik import (
    DESIGNS,
    format_ablation,
    format_snopt,
    format_spread,
    format_table,
    initial_particles,
    run_arm_ik,
)
from drake_svgd.problems.arm_ik import make_arm_ik_problem

COUNTS = [int(n) for n in os.environ.get("DRAKE_SVGD_EXAMPLE_PARTICLES", "10 50 100").split()]
MAX_STEPS = int(os.environ.get("DRAKE_SVGD_EXAMPLE_STEPS", "1000"))
ABLATION = int(os.environ.get("DRAKE_SVGD_EXAMPLE_ABLATION", "50"))
SNOPT = int(os.environ.get("DRAKE_SVGD_EXAMPLE_SNOPT", "50"))
REFERENCE = int(os.environ.get("DRAKE_SVGD_EXAMPLE_REFERENCE", "600"))
OUT_DIR = os.environ.get("DRAKE_SVGD_EXAMPLE_OUT", "results/arm_ik_notebook")

# %% [markdown]
# ## One solve, the way a Drake user writes it
#
# Our design for this problem is the ``"manifold"`` preset (``drake_svgd.stein.methods``):
# one backtracking step per particle, short inner loops with a fast penalty schedule, a
# row-normalised kernel (each particle's own cost pull is not divided by n); the run stops
# two outer iterations after the penalty cap, and the rare particle caught in a local
# conflict of the constraints is moved onto the feasible set by Gauss-Newton. The initial
# particles are drawn in the central half of every joint range.

# %%
arm = make_arm_ik_problem()
box_fraction = DESIGNS["ours"]["Q"][0]
X0 = initial_particles(arm, COUNTS[0], seed=0, box_fraction=box_fraction)
result = SvgdSolver().Solve(arm.prog, X0, SvgdOptions(method="manifold", alpha=10.0,
                                                      max_steps=MAX_STEPS))
print(result.summary())
Q = result.GetParticles(arm.q)
print("restored after SVGD:", result.num_restored, "particles, moved at most",
      f"{result.max_restoration_displacement:.3g}")
print("every particle satisfies CheckSatisfied at 1e-6:",
      all(arm.prog.CheckSatisfied(arm.prog.GetAllConstraints(), q, 1e-6) for q in Q))
print("rotation / distance from the target pose:\n", np.round(arm.pose_errors(Q), 3))

# %% [markdown]
# ## The particles, looked at
#
# ``result.plot(arm.q)`` draws the pair plot of the seven joint angles (colour: cost).
# ``result.show_in_meshcat(plant, scene_graph)`` draws the best particle and the ones
# farthest from each other as translucent robots over the table in Meshcat (served on
# localhost while the kernel runs); ``path=`` also writes the scene as a static HTML page.

# %%
from IPython.display import Image, display  # noqa: E402

os.makedirs(OUT_DIR, exist_ok=True)
pairs = os.path.join(OUT_DIR, "arm_ik_pairs.png")
result.plot(arm.q, path=pairs)
display(Image(filename=pairs))
page = os.path.join(OUT_DIR, "arm_ik_particles.html")
meshcat = result.show_in_meshcat(arm.plant, arm.scene_graph, num_shown=6, path=page)
print("Meshcat:", meshcat.web_url(), "| static page of the particles:", page)

# %% [markdown]
# ## The paper's table, our ablation and the SNOPT comparison

# %%
report = run_arm_ik(particle_counts=COUNTS, p_particle_counts=COUNTS[:2],
                    ablation_particles=ABLATION, max_steps=MAX_STEPS, num_snopt=SNOPT,
                    reference_steps=REFERENCE, out_dir=OUT_DIR)
print(format_table(report))
print(format_ablation(report))
print(format_snopt(report.snopt))

# %% [markdown]
# ## The distribution, not only feasibility
#
# The reference is an independent sampler of the same target: a Metropolis random walk on
# the constraint manifold started from the SNOPT solutions. alpha f of the particles against
# the reference's (a Gaussian in the three free twist coordinates would give chi2_3 / 2).

# %%
print(format_spread(report.spread, report.alpha))

# %% [markdown]
# ## The figure (paper Fig. 4 style), alpha f against the reference, and the four farthest
# solutions

# %%
display(Image(filename=report.figure))
print("Meshcat HTML of the four solutions:", report.meshcat_html)
