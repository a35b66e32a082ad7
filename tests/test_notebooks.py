"""Every notebook in notebooks/ runs top to bottom without errors (nbclient), and the committed files keep outputs."""

import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
MAX_TOTAL_BYTES = 1_500_000


def test_the_three_notebooks_exist():
    assert [p.name for p in NOTEBOOKS] == [
        "01_projection_gradients.ipynb", "02_toy_shielding.ipynb", "03_training_curves.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebook_keeps_outputs(path):
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code), "execute and save the notebook with outputs"
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), "run top to bottom in one kernel"
    assert not any(o.output_type == "error" for c in code for o in c.outputs)
    assert any("image/png" in o.get("data", {}) for c in code for o in c.outputs), "a figure is expected"


def test_notebooks_stay_small():
    assert sum(p.stat().st_size for p in NOTEBOOKS) < MAX_TOTAL_BYTES


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path):
    nb = nbformat.read(path, as_version=4)
    # the kernel must be this interpreter (the venv's), not whatever "python3" is on PATH
    nb.cells.insert(0, nbformat.v4.new_code_cell("import sys; print(sys.executable)"))
    client = NotebookClient(nb, kernel_name="python3", timeout=240, allow_errors=False,
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError on the first failing cell
    assert nb.cells[0].outputs[0]["text"].strip() == sys.executable


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_outputs_name_no_machine_paths_or_library_banners(path):
    nb = nbformat.read(path, as_version=4)
    texts = ["".join(o.get("text", "")) + str(o.get("data", {}).get("text/plain", ""))
             for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    for t in texts:
        assert "pybullet build time" not in t and "/tmp/" not in t and "/home/" not in t and "/work/" not in t, t
