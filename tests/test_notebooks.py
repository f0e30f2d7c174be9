"""The comparison notebooks execute end to end (at a small size)."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("GPTRACK_NOTEBOOK_SIZE", "small")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    assert os.environ["GPTRACK_NOTEBOOK_SIZE"] == "small"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_ships_with_outputs_and_their_reading(path):
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count and c.outputs for c in code), "run it before committing"
    assert not [o for c in code for o in c.outputs if o.output_type == "error"]
    images = [o for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # tracking + learning curve, input effort
    text = "\n".join(c.source for c in nb.cells)
    assert "plot_inputs(" in text and "evaluate(" in text and "tune_lq_tracker(" in text
    if path.name == "compare_cartpole.ipynb":
        assert "true-plant tuning of the LQ sweep" in text
    assert nb.cells[-1].cell_type == "markdown" and len(nb.cells[-1].source) > 300  # the interpretation
