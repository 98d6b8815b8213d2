"""notebooks/quickstart.ipynb: outputs stripped, and its code cells run top to bottom."""

import json
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def _cells():
    return json.loads(NOTEBOOK.read_text())["cells"]


def test_outputs_are_stripped():
    for cell in _cells():
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None


@pytest.mark.slow
def test_code_cells_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for cell in _cells():
        if cell["cell_type"] == "code":
            exec(compile("".join(cell["source"]), str(NOTEBOOK), "exec"), namespace)
    assert namespace["imap"].num_instances > 5
    assert namespace["answer"].stat().st_size > 1000
    live = namespace["live_map"]  # the bag replayed live, without a prior
    assert live.num_instances > 3 and live.features is not None
    assert live.provenance["prior"] is False
