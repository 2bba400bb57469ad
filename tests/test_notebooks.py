"""The notebooks run, top to bottom, on small settings (FACEMORPH_NB_SMALL=1)."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_valid_nbformat(path):
    """Jupyter's own schema accepts the file as stored (a markdown cell with ``outputs`` made JupyterLab warn
    and ``nbformat.validate`` fail, although nbclient ran it)."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.nbformat == 4 and nb.cells


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("FACEMORPH_NB_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert any(p.suffix == ".png" for p in tmp_path.iterdir())
    if path.stem == "quickstart":  # fit_surface(progress=True) shows a bar: a widget, or tqdm's text on stderr
        bars = [o for c in nb.cells if c.cell_type == "code" and "progress=True" in c.source
                for o in c.get("outputs", [])
                if "application/vnd.jupyter.widget-view+json" in o.get("data", {})
                or (o.get("name") == "stderr" and "round" in o.get("text", "") and "|" in o.get("text", ""))]
        assert bars, "no progress bar in the fit cell's output"
