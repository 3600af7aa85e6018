"""The tree passes ``ruff check`` with the project's ``[tool.ruff]`` settings (pyproject.toml)."""
import pathlib
import subprocess

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    tomllib = pytest.importorskip("tomli")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _ruff():
    try:
        from ruff.__main__ import find_ruff_bin
    except ImportError:
        pytest.skip("ruff is not installed (it is in the `test` extra: pip install -e .[test])")
    return find_ruff_bin()


def test_the_ruff_settings_are_the_projects():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]
    assert config["line-length"] == 100 and config["target-version"] == "py310"
    assert {"E", "F", "W", "I", "B"} <= set(config["lint"]["select"])


def test_ruff_check_passes():
    ruff = _ruff()
    # --no-cache: a lint run in a test must not write .ruff_cache into the checkout.
    out = subprocess.run([ruff, "check", "--no-cache", "--output-format", "concise", "."],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"ruff check . found:\n{out.stdout}{out.stderr}"


def test_ruff_lints_the_package_and_not_the_notebooks(tmp_path):
    # The check above could pass by linting nothing: the settings flag an unused import
    # (F401), and the files ruff checks include the package but not the generated notebooks.
    ruff = _ruff()
    bad = tmp_path / "bad.py"
    bad.write_text("import os\n")
    out = subprocess.run([ruff, "check", "--no-cache", "--config",
                          str(ROOT / "pyproject.toml"), str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "F401" in out.stdout
    listed = subprocess.run([ruff, "check", "--no-cache", "--show-files", "."], cwd=ROOT,
                            capture_output=True, text=True, timeout=60).stdout
    assert "drake_svgd/stein/kernels.py" in listed and ".ipynb" not in listed


def test_the_driver_stays_a_short_loop_over_its_parts():
    # The step reads like the paper's algorithm and the run like its outer loop: no part is
    # probed for what it is (the parts' protocols say what they do), no flag steers them.
    import ast
    source = (ROOT / "drake_svgd" / "stein" / "drivers.py").read_text()
    tree = ast.parse(source)
    lengths = {node.name: node.end_lineno - node.lineno + 1 for node in ast.walk(tree)
               if isinstance(node, ast.FunctionDef)}
    assert lengths["build_step"] <= 80 and lengths["run"] <= 60, lengths
    getattrs = [ast.unparse(n) for n in ast.walk(tree) if isinstance(n, ast.Call)
                and getattr(n.func, "id", None) == "getattr"]
    assert len(getattrs) <= 2, getattrs
    # ``type(part) is ...``: a driver asking what a part is.
    type_tests = [ast.unparse(n) for n in ast.walk(tree) if isinstance(n, ast.Compare)
                  and isinstance(n.left, ast.Call) and getattr(n.left.func, "id", None) == "type"]
    assert not type_tests, type_tests


def test_at_most_two_functions_of_the_package_are_complex():
    # ruff's McCabe complexity above 15: at most two functions in drake_svgd/.
    ruff = _ruff()
    out = subprocess.run([ruff, "check", "--no-cache", "--select", "C901", "--config",
                          "lint.mccabe.max-complexity = 15", "--output-format", "concise",
                          "drake_svgd"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    flagged = [line for line in out.stdout.splitlines() if "C901" in line]
    assert len(flagged) <= 2, "\n".join(flagged)
