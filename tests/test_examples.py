"""Each example notebook runs end to end on a real Jupyter kernel, at a tiny size."""
from notebook_runner import ROOT, notebook_text, run_notebook


def test_toy_2d_notebook_runs(tmp_path):
    out = tmp_path / "out"
    nb = run_notebook(ROOT / "examples" / "toy_2d" / "toy_2d.ipynb",
                       {"DRAKE_SVGD_EXAMPLE_PARTICLES": "40", "DRAKE_SVGD_EXAMPLE_STEPS": "40",
                        "DRAKE_SVGD_EXAMPLE_OUT": str(out)}, tmp_path)
    text = notebook_text(nb)
    assert "| p | quadratic_penalty |" in text
    assert (out / "toy_2d.png").stat().st_size > 10_000
    # The pictures: the pair plot, and ArviZ's summary of the Metropolis chains.
    assert (out / "toy_2d_pairs.png").stat().st_size > 10_000
    assert "ess_bulk" in text and "x[1]" in text
