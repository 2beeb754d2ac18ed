"""Both tutorial notebooks run top to bottom on a tiny world (nbclient, the venv's own kernel)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NB_DIR = Path(__file__).resolve().parents[2] / "notebooks"


@pytest.fixture(scope="module")
def nb_env(tmp_path_factory):
    old = {k: os.environ.get(k) for k in ("MTPP_NB_DATA_DIR", "MTPP_NB_TINY", "MTPP_NB_CKPT")}
    os.environ.update(MTPP_NB_DATA_DIR=str(tmp_path_factory.mktemp("nb-data")), MTPP_NB_TINY="1")
    os.environ.pop("MTPP_NB_CKPT", None)
    yield Path(os.environ["MTPP_NB_DATA_DIR"])
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def run(name: str, cwd: Path):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit notebooks without outputs"
    nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}
    ).execute()
    return nb


def test_data_and_lanes_notebook(nb_env):
    nb = run("01_data_and_lanes.ipynb", nb_env)
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "lanes stitched" in text and list((nb_env / "notebook_figures").glob("lanes_*.png"))


def test_predictions_notebook(nb_env):
    run("02_predictions.ipynb", nb_env)
    assert (nb_env / "notebook_runs" / "tiny" / "checkpoints" / "last.ckpt").exists()
    assert len(list((nb_env / "notebook_figures").glob("pred_*.png"))) >= 1
