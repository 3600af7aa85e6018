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
# # Constrained Stein ICP (paper Sec. V-C) with drake_svgd
#
# A can stands on a round table. Drake's VTK renderer gives a partial-view depth cloud; the
# ICP cost compares a random subset of a (slightly mis-sized) can model with it. We sample
# p(x) ∝ exp(-α f(x)) over the can's pose x = [p_WO, r] (r: scaled axis-angle) with the Q
# method and the SE(3) kernel, drawing a fresh model subset before every gradient step.
# Initial positions are uniform over the table; the first fifth of the steps uses a capture
# cost (model vs the object's points, both ways, untruncated) that pulls every particle
# towards the can, then the paper's truncated cost takes over. With the table constraints
# (above the table, on the table, upright) the particles start with any orientation and end
# exactly upright (a closed-form projection, the run's last move, finishes what the penalty
# leaves);
# without them, as Stein ICP starts (small roll and pitch).
#
# Sizes come from environment variables so the test suite can run this notebook small.

# %%
import os

import numpy as np

from drake_svgd import SvgdSolver
from drake_svgd.experiments.pose_estimation import (
    format_table,
    make_options,
    projection_report,
    run_pose_estimation,
    table_position_box,
)
from drake_svgd.problems.pose_estimation import (
    TABLE_HEIGHT,
    TABLE_RADIUS,
    make_pose_problem,
    render_scene_cloud,
    sample_model_cloud,
)

NUM_PARTICLES = int(os.environ.get("DRAKE_SVGD_EXAMPLE_PARTICLES", "300"))
MAX_STEPS = int(os.environ.get("DRAKE_SVGD_EXAMPLE_STEPS", "500"))
OUT_DIR = os.environ.get("DRAKE_SVGD_EXAMPLE_OUT", "results/pose_estimation_notebook")

# %% [markdown]
# ## One solve, the way a Drake user writes it
#
# The program holds the ICP cost and the table constraints; the kernel, the step rule, the
# per-step resampling, the capture stage and the closed-form projection onto the constraints
# that ends the run (`finish=(problem.projection(),)`) are options (`make_options` spells out
# the experiment's). The result describes the projected particles: its violations, status
# and costs are theirs; the projection's report keeps what SVGD itself reached.

# %%
scene, metadata = render_scene_cloud(seed=0)
model = sample_model_cloud(2000, np.random.default_rng(1))
subset_rng = np.random.default_rng(2)
problem = make_pose_problem(scene, model, rng=subset_rng, outlier_cost="d_max",
                            X_WO_true=metadata.X_WO,
                            position_box=table_position_box(TABLE_RADIUS, TABLE_HEIGHT))
print(f"scene cloud: {scene.shape[0]} points; constraints:",
      [b.evaluator().get_description() for b in problem.prog.GetAllConstraints()])
X0 = problem.initial_particles(NUM_PARTICLES, np.random.default_rng(3), kind="broad")
# Q method + quadratic penalty, SE(3) kernel, annealed Adam, a fresh subset every step:
options = make_options(problem, subset_rng, formulation="quadratic_penalty",
                       max_steps=MAX_STEPS, capture_steps=MAX_STEPS // 5)
recipe = options.recipe
print({"alpha": options.alpha, "method": recipe.name, "formulation": recipe.formulation.name,
       "inner_max_steps": recipe.budget.inner_max_steps,
       "finish": [p.name for p in recipe.finish]},
      type(options.kernel).__name__, type(options.step_rule).__name__)
result = SvgdSolver().Solve(problem.prog, X0, options)
print(result.summary())
projection = projection_report(result)
errors = problem.pose_errors(result.particles)
print(f"median position error {1e3 * np.median(errors.position_norm):.1f} mm, "
      f"max tilt before the projection {projection['max_tilt_before']:.1e} rad, "
      f"after {problem.tilt(result.particles).max():.1e} rad; "
      f"max violation {result.violations.max():.1e}")

# %% [markdown]
# ## The particles' positions
#
# ``result.plot(variables)`` draws the pair plot of the variables named (here the can's
# position ``p_WO``, all three of its elements), colour = cost.

# %%
from IPython.display import Image, display  # noqa: E402

os.makedirs(OUT_DIR, exist_ok=True)
pairs = os.path.join(OUT_DIR, "pose_estimation_pairs.png")
result.plot("p_WO", path=pairs)
display(Image(filename=pairs))

# %% [markdown]
# ## Every case: constrained (quadratic penalty, augmented Lagrangian) and unconstrained
# (Stein ICP's start, broad start)

# %%
report = run_pose_estimation(num_particles=NUM_PARTICLES, max_steps=MAX_STEPS, out_dir=OUT_DIR)
print(format_table(report))

# %% [markdown]
# ## The figures (paper Figs. ICP_with_constraints and ICP_without_constraints)

# %%
for name in ("constrained_qp", "unconstrained_icp", "comparison"):
    display(Image(filename=report.figures[name]))
