"""Execute the example notebooks top to bottom (small data by default; full size with -m slow)."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _run(path: Path, monkeypatch, small: bool, timeout: int):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    # the kernel must import this checkout's cagejax, and run headless
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("CAGEJAX_NOTEBOOK_SMALL", "1" if small else "0")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=timeout,
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    return nb


# the heavier notebooks run small in the slow set only (and full size there too), keeping the
# default suite short
_HEAVY = {"02_compare_coordinates", "03_cage_fitting", "04_augmentation", "05_systems"}
_SMALL = [pytest.param(p, marks=pytest.mark.slow) if p.stem in _HEAVY else p for p in NOTEBOOKS]


@pytest.mark.parametrize("path", _SMALL, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_small(path, monkeypatch):
    _run(path, monkeypatch, small=True, timeout=300)
    assert list((path.parent / "figures").glob(f"{path.stem[:2]}_*.png"))


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_full(path, monkeypatch):
    _run(path, monkeypatch, small=False, timeout=1800)


def test_notebooks_are_committed_without_outputs():
    import json

    assert len(NOTEBOOKS) == 5
    for path in NOTEBOOKS:
        nb = json.loads(path.read_text())
        for cell in nb["cells"]:
            if cell["cell_type"] == "code":
                assert cell["outputs"] == [] and cell["execution_count"] is None, path.name
