"""The Stein ICP example notebook runs end to end on a real Jupyter kernel, at a tiny size."""
import pytest
from notebook_runner import ROOT, notebook_text, run_notebook


@pytest.mark.slow
def test_pose_estimation_notebook_runs(tmp_path):
    out = tmp_path / "out"
    nb = run_notebook(ROOT / "examples" / "pose_estimation" / "pose_estimation.ipynb",
                      {"DRAKE_SVGD_EXAMPLE_PARTICLES": "12", "DRAKE_SVGD_EXAMPLE_STEPS": "30",
                       "DRAKE_SVGD_EXAMPLE_OUT": str(out)}, tmp_path)
    text = notebook_text(nb)
    assert "| constrained_qp (quadratic_penalty) | broad, table |" in text
    assert "| unconstrained_icp | stein_icp, table |" in text
    assert "max tilt before the projection" in text
    for name in ("constrained_qp", "unconstrained_icp"):
        assert (out / f"pose_estimation_{name}.png").stat().st_size > 20_000
    assert (out / "pose_estimation_pairs.png").stat().st_size > 10_000
