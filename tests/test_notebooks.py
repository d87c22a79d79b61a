"""Every notebook in notebooks/ runs top to bottom (so the examples cannot rot).

The notebooks check what they print with ``assert`` cells; nbclient raises
``CellExecutionError`` at the first cell that raises, which is what fails the test.
"""

import pathlib

import nbclient
import nbformat
import pytest
from nbclient.exceptions import CellExecutionError

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def execute(nb: nbformat.NotebookNode, cwd: pathlib.Path) -> None:
    """Run ``nb`` in a fresh kernel with working directory ``cwd``; raises
    ``CellExecutionError`` at the first cell that raises (the later cells do not run)."""
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}
    )
    client.execute()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path):
    execute(nbformat.read(path, as_version=4), tmp_path)


def test_a_failing_assert_in_a_notebook_fails_the_test(tmp_path):
    cells = ["x = 1", "assert x == 2, 'x is not 2'", "open('after', 'w').close()"]
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(c) for c in cells])
    with pytest.raises(CellExecutionError, match="x is not 2"):
        execute(nb, tmp_path)
    assert not (tmp_path / "after").exists()  # execution stopped at the failing cell
