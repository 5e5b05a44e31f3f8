"""The notebooks in notebooks/: run top to bottom on small data, stored without outputs.

Every ``notebooks/*.ipynb`` is found automatically: a new notebook needs no change here, unless it
needs data from outside the repository (add it to :data:`NEEDS`) or is too slow even on small data
(add it to :data:`SLOW`).

A notebook runs in this process, its code cells in order in one fresh namespace, with the working
directory ``notebooks/`` (as Jupyter starts a kernel), matplotlib's Agg backend and
``LPVJAX_NOTEBOOK_SMALL=1``, which each notebook's first code cell reads to shrink its problem;
``LPVJAX_NOTEBOOK_OUT`` points at a temporary folder for the files a notebook writes. As in
Jupyter, a cell's last expression is evaluated as its result, and a matplotlib Figure result is
drawn (to PNG in memory), so errors that only show when a figure is drawn fail here too. A cell
that raises fails the test with the notebook, the cell number and its source. No Jupyter
packages are needed, so IPython magics (``%...``) and shell escapes (``!...``) are not allowed.
"""

from __future__ import annotations

import ast
import importlib.util
import io
import json
import linecache
import traceback
from pathlib import Path

import matplotlib
import pytest
from matplotlib.figure import Figure

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))

#: Real measured data (Plett, CC BY-NC-SA 4.0), as in conftest.py; the notebook finds it by its own default path.
PLETT = ROOT.parent / "shared" / "data" / "plett_a123"
#: Notebooks that need files outside the repository: skipped when the file is absent. Such a notebook
#: must set ``HAVE_DATA`` (True when it found its data; without them it must still run, doing nothing).
NEEDS = {"a123_real_data.ipynb": PLETT / "campaign.json"}
#: Notebooks that take long even on small data, marked ``slow`` (still run by default; ``-m "not slow"``
#: leaves them out). The A123 one fits three ~10 h tests of 37k samples: 40-65 s on a shared 2-core machine.
SLOW = {"a123_real_data.ipynb"}


def read_notebook(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def cell_source(cell: dict) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def code_cells(nb: dict) -> list[tuple[int, str]]:
    """``[(index among all cells, source)]`` of the code cells, in order."""
    return [(k, cell_source(c)) for k, c in enumerate(nb["cells"]) if c.get("cell_type") == "code"]


def _show(value) -> None:
    """What Jupyter does with a cell's result, as far as it can fail: draw a Figure."""
    if isinstance(value, Figure):
        value.savefig(io.BytesIO(), format="png", dpi=40)


def run_notebook(path: Path) -> dict:
    """Execute the code cells of ``path`` in order in one fresh namespace; returns the namespace."""
    ns: dict = {"__name__": "__main__"}
    for n, (index, source) in enumerate(code_cells(read_notebook(path)), start=1):
        where = f"{path.name}, code cell {n} (cell {index} of the notebook)"
        linecache.cache[where] = (len(source), None, source.splitlines(True), where)  # source lines in tracebacks
        try:
            tree = ast.parse(source, filename=where)
            last = tree.body.pop() if tree.body and isinstance(tree.body[-1], ast.Expr) else None
            exec(compile(tree, where, "exec"), ns)  # noqa: S102 - running the notebook is the test
            if last is not None:
                _show(eval(compile(ast.Expression(last.value), where, "eval"), ns))
        except Exception:  # noqa: BLE001 - any error in a cell fails the test, naming the cell
            pytest.fail(f"{where} raised:\n\n{traceback.format_exc()}\n--- source of that cell ---\n{source}",
                        pytrace=False)
        finally:
            linecache.cache.pop(where, None)
    return ns


@pytest.fixture
def notebook_env(monkeypatch, tmp_path):
    """Small data, Agg backend, cwd notebooks/, outputs to a temporary folder, no data path override."""
    monkeypatch.setenv("LPVJAX_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("LPVJAX_NOTEBOOK_OUT", str(tmp_path / "out"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.delenv("LPVJAX_A123", raising=False)
    matplotlib.use("Agg")
    monkeypatch.chdir(NOTEBOOK_DIR)
    return tmp_path


def _params(names):
    return [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in names]


def test_notebooks_found():
    assert {"quickstart.ipynb", "paper_workflow.ipynb", "a123_real_data.ipynb"} <= set(NOTEBOOKS)


@pytest.mark.parametrize("name", _params(NOTEBOOKS))
def test_notebook_runs(name, notebook_env):
    need = NEEDS.get(name)
    if need is not None and not need.exists():
        pytest.skip(f"{name} needs {need}, which is absent")
    ns = run_notebook(NOTEBOOK_DIR / name)
    if need is not None:
        assert ns.get("HAVE_DATA") is True, f"{name} did not find its data at its default path (expected {need})"


def test_a123_notebook_without_data(notebook_env, monkeypatch):
    """Without the data folder the notebook says so and runs to the end, doing nothing."""
    monkeypatch.setenv("LPVJAX_A123", str(notebook_env / "no-such-folder"))
    ns = run_notebook(NOTEBOOK_DIR / "a123_real_data.ipynb")
    assert ns["HAVE_DATA"] is False


# --------------------------------------------------------------------------
# how the notebooks are stored


def _load_strip_outputs():
    spec = importlib.util.spec_from_file_location("strip_outputs", NOTEBOOK_DIR / "strip_outputs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_stored_without_outputs(name):
    nb = read_notebook(NOTEBOOK_DIR / name)
    dirty = [n for n, c in enumerate((c for c in nb["cells"] if c.get("cell_type") == "code"), start=1)
             if c.get("outputs") or c.get("execution_count") is not None]
    assert not dirty, (f"{name}: code cells {dirty} carry outputs or execution counts; run "
                       "`python notebooks/strip_outputs.py` before committing.")
    assert not _load_strip_outputs().strip(nb), (
        f"{name}: holds run metadata (widgets, execution times); run `python notebooks/strip_outputs.py`.")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_conventions(name):
    nb = read_notebook(NOTEBOOK_DIR / name)
    assert nb.get("nbformat") == 4, f"{name}: nbformat {nb.get('nbformat')!r}, expected 4"
    cells = code_cells(nb)
    assert cells, f"{name}: has no code cells"
    assert "LPVJAX_NOTEBOOK_SMALL" in cells[0][1], (
        f"{name}: the first code cell must read its parameters, LPVJAX_NOTEBOOK_SMALL among them, so that "
        "the test runs it on small data.")
    for n, (_, source) in enumerate(cells, start=1):
        bad = [ln for ln in source.splitlines() if ln.lstrip().startswith(("%", "!"))]
        assert not bad, f"{name}, code cell {n}: IPython magics / shell escapes {bad} cannot run in the test."


def test_strip_outputs_script(tmp_path):
    mod = _load_strip_outputs()
    nb = {
        "cells": [
            {"cell_type": "markdown", "id": "a", "metadata": {}, "source": ["# title"]},
            {"cell_type": "code", "id": "b", "execution_count": 3, "source": ["1 + 1"],
             "metadata": {"execution": {"iopub.status.idle": "2025-01-01"}, "tags": ["keep"]},
             "outputs": [{"output_type": "execute_result", "data": {"text/plain": ["2"]}, "metadata": {},
                          "execution_count": 3}]},
        ],
        "metadata": {"kernelspec": {"name": "python3"}, "widgets": {"state": {}}},
        "nbformat": 4,
        "nbformat_minor": 5,
    }
    path = tmp_path / "dirty.ipynb"
    path.write_text(json.dumps(nb))
    assert mod.main([str(path), "--check"]) == 1
    assert json.loads(path.read_text()) == nb  # --check changes nothing
    assert mod.main([str(path)]) == 0
    clean = json.loads(path.read_text())
    code = clean["cells"][1]
    assert code["outputs"] == [] and code["execution_count"] is None
    assert code["metadata"] == {"tags": ["keep"]} and code["source"] == ["1 + 1"]
    assert clean["metadata"] == {"kernelspec": {"name": "python3"}}
    assert mod.main([str(path), "--check"]) == 0
    before = path.read_text()
    assert mod.main([str(path)]) == 0 and path.read_text() == before  # idempotent
