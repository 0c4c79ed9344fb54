"""Every notebook in notebooks/ runs top to bottom (executed with nbclient).

The notebook runs to its end with ``allow_errors=True`` so that the assertion below is the
check: it fails on any cell that raised, naming the cell and the error. (With nbclient's
default, ``execute`` raised at the first failing cell and the assertion after it could
never fail.)
"""
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def _errors(nb):
    """(cell index, 'Name: value') of every error output of an executed notebook."""
    return [(i, f"{o.get('ename')}: {o.get('evalue')}") for i, c in enumerate(nb.cells) if c.cell_type == "code"
            for o in c.get("outputs", []) if o.get("output_type") == "error"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", allow_errors=True,
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    errors = _errors(nb)
    assert not errors, f"{path.name}: cells that raised: {errors}"


def test_the_error_check_can_fail():
    """The check above sees a raising cell (a one-cell notebook that divides by zero)."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("1 / 0"), nbformat.v4.new_code_cell("x = 1")])
    nbclient.NotebookClient(nb, timeout=60, kernel_name="python3", allow_errors=True).execute()
    assert _errors(nb) == [(0, "ZeroDivisionError: division by zero")]


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/ holds no notebook"
