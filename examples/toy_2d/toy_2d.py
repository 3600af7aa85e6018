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
# # The paper's 2D example with drake_svgd
#
# f(x) = x1 + x2 on the disk x1² + x2² ≤ 2, box [-2, 2]², α = 1 (the paper states neither α
# nor the box). We sample p(x) ∝ exp(-α f(x)) on the disk with every method and formulation
# and score each particle set by its EMD to exact rejection samples.
#
# Sizes come from environment variables so the test suite can run this notebook small.

# %%
import os

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.experiments.toy_2d import format_table, run_toy_2d
from drake_svgd.problems.toy_2d import make_toy_2d_problem

NUM_PARTICLES = int(os.environ.get("DRAKE_SVGD_EXAMPLE_PARTICLES", "2000"))
MAX_STEPS = int(os.environ.get("DRAKE_SVGD_EXAMPLE_STEPS", "1000"))
OUT_DIR = os.environ.get("DRAKE_SVGD_EXAMPLE_OUT", "results/toy_2d_notebook")

# %% [markdown]
# ## One solve, the way a Drake user writes it

# %%
if __name__ == "__main__":
    toy = make_toy_2d_problem(alpha=1.0)
    result = SvgdSolver().Solve(toy.prog, None, SvgdOptions(num_particles=NUM_PARTICLES,
                                                            alpha=1.0, seed=0,
                                                            max_steps=MAX_STEPS))
    print(result.summary())
    print("best particle", result.GetSolution(toy.x), "cost", result.get_optimal_cost())
    print("particles", result.GetParticles(toy.x).shape,
          "all satisfy CheckSatisfied at 1e-6:",
          all(toy.prog.CheckSatisfied(toy.prog.GetAllConstraints(), p, 1e-6)
              for p in result.GetParticles(toy.x)))

# %% [markdown]
# ## The particles, looked at
#
# ``result.plot()`` draws the particles' pair plot (colour: cost). ``result.to_inference_data()``
# gives an ArviZ ``InferenceData`` (the ``diagnostics`` extra: ``pip install
# "drake_svgd[diagnostics]"``): the draws under the program's variable names, each
# particle's chain of Metropolis moves (the default's finish) as a chain, so
# ``arviz.summary`` reports effective sample sizes and R-hat.

# %%
from IPython.display import Image, display  # noqa: E402

if __name__ == "__main__":
    import arviz

    os.makedirs(OUT_DIR, exist_ok=True)
    result.plot(path=os.path.join(OUT_DIR, "toy_2d_pairs.png"))
    display(Image(filename=os.path.join(OUT_DIR, "toy_2d_pairs.png")))
    print(arviz.summary(result.to_inference_data()))

# %% [markdown]
# ## Every cell of the paper's table, plus our default
#
# The cells run in parallel worker processes (``workers``, one per CPU unless given), each
# printing a line as it finishes. The workers are spawned, and a spawned worker imports the
# script that started it: run as a plain script, this file keeps its work under
# ``if __name__ == "__main__"`` so the workers do not repeat it (in Jupyter the test is
# always true).

# %%
if __name__ == "__main__":
    report = run_toy_2d(num_particles=NUM_PARTICLES, max_steps=MAX_STEPS, out_dir=OUT_DIR)
    print(format_table(report))

# %% [markdown]
# ## The figure (paper Fig. 1 style)

# %%
if __name__ == "__main__":
    display(Image(filename=report.figure))
