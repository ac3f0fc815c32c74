"""The notebooks execute top to bottom on the small result files kept in the repo (so they cannot rot)."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


@pytest.mark.parametrize("name", ["paper_results.ipynb", "benchmarks.ipynb"])
def test_notebook_executes(name, tmp_path, monkeypatch):
    monkeypatch.setenv("WSTS_NOTEBOOK_DIR", str(NOTEBOOKS))
    monkeypatch.setenv("WSTS_REPORT_DIR", str(tmp_path / "report"))
    monkeypatch.setenv("WSTS_BOOTSTRAP_REPS", "500")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    if name == "paper_results.ipynb":
        assert os.path.exists(tmp_path / "report" / "table.md")
