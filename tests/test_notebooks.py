"""Every notebook in notebooks/ runs top to bottom (nbclient), so none of them rots.

The quickstart notebook is the documentation's getting-started page (docs/quickstart.ipynb links
to it): ``mkdocs build --strict`` in tests/test_docs.py executes it and fails on an error in any
cell, so it is not run a second time here. Each other notebook executes in a fresh python3 kernel whose working directory is notebooks/, with the
repository on PYTHONPATH (so a checkout works without installation) and matplotlib on the
inline backend (headless, as a reader's kernel: figures become PNG outputs, which are counted). The
python code blocks of the guides in DOC_PAGES run too, each page in one namespace, in the order
the blocks appear.
"""

import os
import pathlib
import re

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
ALL_NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
QUICKSTART = REPO / "notebooks" / "quickstart.ipynb"
NOTEBOOKS = [p for p in ALL_NOTEBOOKS if p != QUICKSTART]
DOC_PAGES = [REPO / "docs" / name for name in ("imitation.md", "own_mdp.md", "reward_models.md", "evaluating.md")]
# notebooks whose point is their figures: at least this many PNG outputs
MIN_IMAGES = {"highway.ipynb": 2}
# notebooks whose time is running long fits, not compiling: their kernels compile with jax's
# default optimisations, not the suite's unoptimised LLVM kernels (tests/conftest.py)
RUNTIME_BOUND = {"intersection.ipynb", "routes.ipynb"}


def test_notebooks_are_valid_and_the_site_executes_the_quickstart():
    """Every notebook is valid nbformat with code cells and a python3 kernel; the site's
    getting-started page is the quickstart notebook itself, executed by the docs build."""
    import nbformat
    import yaml

    assert QUICKSTART in ALL_NOTEBOOKS and len(NOTEBOOKS) >= 3
    for path in ALL_NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        assert any(c.cell_type == "code" for c in nb.cells), path.name
        assert nb.metadata.get("kernelspec", {}).get("name") == "python3", path.name
    assert (REPO / "docs" / "quickstart.ipynb").resolve() == QUICKSTART.resolve()
    config = yaml.load((REPO / "mkdocs.yml").read_text(), Loader=yaml.BaseLoader)
    [jupyter] = [p["mkdocs-jupyter"] for p in config["plugins"] if isinstance(p, dict) and "mkdocs-jupyter" in p]
    assert jupyter["execute"] == "true" and jupyter["allow_errors"] == "false", jupyter
    assert "quickstart.ipynb" in jupyter["include"]
    assert {"Getting started": "quickstart.ipynb"} in config["nav"]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("PYTHONPATH", str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # not Agg: under Agg plt.show() renders nothing, and MIN_IMAGES checks the figures exist
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    if path.name in RUNTIME_BOUND:
        monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
    nb = nbformat.read(path, as_version=4)
    # startup_timeout: a kernel starting on a loaded 2-core machine (both workers busy) missed
    # nbclient's default 60 s once
    client = NotebookClient(
        nb, timeout=600, startup_timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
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
