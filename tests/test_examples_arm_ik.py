"""The arm IK example notebook runs end to end on a real Jupyter kernel, at a tiny size."""
import pytest
from notebook_runner import ROOT, notebook_text, run_notebook


@pytest.mark.slow
def test_arm_ik_notebook_runs(tmp_path):
    out = tmp_path / "out"
    nb = run_notebook(ROOT / "examples" / "arm_ik" / "arm_ik.ipynb",
                      {"DRAKE_SVGD_EXAMPLE_PARTICLES": "6", "DRAKE_SVGD_EXAMPLE_STEPS": "60",
                       "DRAKE_SVGD_EXAMPLE_ABLATION": "0", "DRAKE_SVGD_EXAMPLE_SNOPT": "3",
                       "DRAKE_SVGD_EXAMPLE_REFERENCE": "10",
                       "DRAKE_SVGD_EXAMPLE_OUT": str(out)}, tmp_path)
    text = notebook_text(nb)
    assert "| Q/augmented_lagrangian (ours) | 6 |" in text
    assert "| SNOPT solves |" in text
    assert "| reference (random walk) |" in text
    assert (out / "arm_ik.png").stat().st_size > 10_000
    assert (out / "arm_ik_pairs.png").stat().st_size > 10_000
    assert "static page of the particles:" in text
    assert (out / "arm_ik_particles.html").stat().st_size > 1_000_000  # Meshcat's viewer
