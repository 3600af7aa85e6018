"""The trajectory example notebook runs end to end on a real Jupyter kernel, at a tiny size."""
import pytest
from notebook_runner import ROOT, notebook_text, run_notebook


@pytest.mark.slow
def test_trajectory_notebook_runs(tmp_path):
    out = tmp_path / "out"
    nb = run_notebook(ROOT / "examples" / "trajectory" / "trajectory.ipynb",
                      {"DRAKE_SVGD_EXAMPLE_PARTICLES": "3", "DRAKE_SVGD_EXAMPLE_STEPS": "40",
                       "DRAKE_SVGD_EXAMPLE_TRIALS": "1", "DRAKE_SVGD_EXAMPLE_IPOPT": "0",
                       "DRAKE_SVGD_EXAMPLE_OUT": str(out)}, tmp_path)
    text = notebook_text(nb)
    assert "| straight | SNOPT |" in text and "| p | quadratic_penalty |" in text
    assert "every path passes the clearance check:" in text
    assert (out / "trajectory_comparison_straight.png").stat().st_size > 10_000
    assert (out / "trajectory_pairs.png").stat().st_size > 10_000
