"""Run an example notebook on a real Jupyter kernel (shared by the example tests)."""
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_notebook(path: Path, env: dict, tmp_path: Path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    import jupytext
    script = path.with_suffix(".py")
    notebook = nbformat.read(path, as_version=4)
    # The committed notebook must be the script's pairing, not a stale copy.
    paired = jupytext.read(script)
    assert [c.source for c in notebook.cells] == [c.source for c in paired.cells], (
        f"{path.name} is out of date: run `jupytext --sync {script}`")
    # The kernel imports this checkout's drake_svgd, whichever one is installed.
    path = os.environ.get("PYTHONPATH")
    env = {**env, "PYTHONPATH": os.pathsep.join([str(ROOT)] + ([path] if path else []))}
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


def notebook_text(notebook) -> str:
    """All text the notebook's code cells printed, joined (what the tests search in)."""
    return "\n".join(o.get("text", "") for c in notebook.cells if c.cell_type == "code"
                     for o in c.get("outputs", []))
