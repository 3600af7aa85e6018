"""Each example notebook runs end to end on a real Jupyter kernel, at a tiny size."""
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run_notebook(path: Path, env: dict, tmp_path: Path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    import jupytext
    script = path.with_suffix(".py")
    notebook = nbformat.read(path, as_version=4)
    # The committed notebook must be the script's pairing, not a stale copy.
    paired = jupytext.read(script)
    assert [c.source for c in notebook.cells] == [c.source for c in paired.cells], (
        f"{path.name} is out of date: run `jupytext --sync {script}`")
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        client = nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3",
                                         resources={"metadata": {"path": str(tmp_path)}})
        client.execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return notebook


def test_toy_2d_notebook_runs(tmp_path):
    out = tmp_path / "out"
    nb = _run_notebook(ROOT / "examples" / "toy_2d" / "toy_2d.ipynb",
                       {"DRAKE_SVGD_EXAMPLE_PARTICLES": "40", "DRAKE_SVGD_EXAMPLE_STEPS": "40",
                        "DRAKE_SVGD_EXAMPLE_OUT": str(out)}, tmp_path)
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.get("outputs", []))
    assert "| p | quadratic_penalty |" in text
    assert (out / "toy_2d.png").stat().st_size > 10_000
