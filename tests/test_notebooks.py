"""Every notebook in notebooks/ runs top to bottom (nbclient), so none of them rots.

Each notebook executes in a fresh python3 kernel whose working directory is notebooks/, with the
repository on PYTHONPATH (so a checkout works without installation) and matplotlib on the
inline backend (headless, as a reader's kernel: figures become PNG outputs, which are counted). The
python code blocks of docs/imitation.md run too, in one namespace, in the order they appear.
"""

import os
import pathlib
import re

import pytest
from conftest import SUITE_LLVM_LEVEL

REPO = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
DOC_PAGES = [REPO / "docs" / "imitation.md"]
# notebooks whose point is their figures: at least this many PNG outputs
MIN_IMAGES = {"highway.ipynb": 2}
# notebooks whose time is running long fits, not compiling: their kernels compile at LLVM level 1,
# not the suite's level 0 (tests/conftest.py). Measured here, one notebook alone, CPU seconds:
# intersection 45 at level 0 vs 28 at level 1, routes 32 vs 22.
RUNTIME_BOUND = {"intersection.ipynb", "routes.ipynb"}


def test_the_quickstart_notebook_exists():
    assert (REPO / "notebooks" / "quickstart.ipynb") in NOTEBOOKS


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("PYTHONPATH", str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # not Agg: under Agg plt.show() renders nothing, and MIN_IMAGES checks the figures exist
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    if path.name in RUNTIME_BOUND:  # replaces the suite's own flag only: a user's level is kept
        monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "").replace(
            f"--xla_backend_optimization_level={SUITE_LLVM_LEVEL}", "--xla_backend_optimization_level=1"))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    assert code_cells, f"{path.name} has no code cells"
    for cell in code_cells:
        for out in cell.get("outputs", []):
            assert out.get("output_type") != "error", f"{path.name}: {out.get('ename')}"
    images = [o for c in code_cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= MIN_IMAGES.get(path.name, 0), f"{path.name}: {len(images)} figures"


def _python_blocks(text: str):
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.mark.slow
@pytest.mark.parametrize("page", DOC_PAGES, ids=[p.name for p in DOC_PAGES])
def test_doc_page_code_runs(page, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    blocks = _python_blocks(page.read_text())
    assert blocks, f"{page.name} has no python code blocks"
    namespace = {"__name__": "__doc_page__"}
    for i, block in enumerate(blocks):
        try:
            exec(compile(block, f"{page.name}[block {i}]", "exec"), namespace)
        except Exception as e:  # pragma: no cover - the message names the block
            raise AssertionError(f"{page.name} code block {i} failed: {e!r}\n{block}") from e
