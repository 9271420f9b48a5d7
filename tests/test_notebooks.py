"""The notebooks run top to bottom on tiny sizes (the randomised fixture model, a small generated world)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

pytestmark = pytest.mark.slow

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


@pytest.mark.parametrize("name, figures, expected", [
    ("quickstart.ipynb", 2, "a 5-frame sequence (1, "),
    ("sequences.ipynb", 1, "padded to 5 in a batch vs alone"),
    ("attention.ipynb", 2, "head: mass outside the dustbin per patch"),
])
def test_notebook_runs(name, figures, expected, tmp_path, monkeypatch):
    monkeypatch.setenv("UNIPR3D_NOTEBOOK_WORKDIR", str(tmp_path))
    monkeypatch.setenv("UNIPR3D_DEMO_MODEL", str(tmp_path / "no_demo_model"))  # the fixture model, always
    monkeypatch.setenv("UNIPR3D_NOTEBOOK_FRAMES", "24")
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(notebook, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert expected in text
    assert "unipr3d_tiny" in text  # the notebook said which model it used
    assert sum("image/png" in o.get("data", {}) for o in outputs) == figures
