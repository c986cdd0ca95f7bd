"""The notebooks in docs/notebooks run, at small sizes, so that they cannot rot.

Each is rebuilt from its cells in build_notebooks.py and executed in a fresh kernel with
NODE_RL_NOTEBOOK_SMALL=1; a cell that raises fails the test. The committed .ipynb files must
hold the same cells as build_notebooks.py (with their full-size outputs).
"""

from pathlib import Path

import nbformat
import pytest

from docs_scripts import load_script

NOTEBOOKS = Path(__file__).resolve().parents[1] / "docs" / "notebooks"


builder = load_script(NOTEBOOKS / "build_notebooks.py")


@pytest.mark.parametrize("name", sorted(builder.NOTEBOOKS))
def test_notebook_executes_at_small_size(name, monkeypatch):
    monkeypatch.setenv(builder.SMALL_FLAG, "1")
    notebook = builder.execute(builder.build(name), timeout_s=600)
    code_cells = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert all(cell.get("execution_count") for cell in code_cells)
    assert not any(output.get("output_type") == "error" for cell in code_cells for output in cell.outputs)


@pytest.mark.parametrize("name", sorted(builder.NOTEBOOKS))
def test_committed_notebook_matches_its_cells_and_has_outputs(name):
    committed = nbformat.read(NOTEBOOKS / name, as_version=4)
    built = builder.build(name)
    assert [c.source for c in committed.cells] == [c.source for c in built.cells]
    assert any(cell.get("outputs") for cell in committed.cells if cell.cell_type == "code")
    images = [o for c in committed.cells if c.cell_type == "code"
              for o in c.outputs if "image/png" in o.get("data", {})]
    assert images, "the committed notebook should show its plots"
