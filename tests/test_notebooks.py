"""The notebooks are stored with their outputs (``python -m h3o.notebooks``), and those outputs still match, in kind,
what the notebooks' code produces: each is executed end to end on tiny settings (given through H3O_NOTEBOOK_PARAMS)
and every code cell must give the kinds of output it stored (a figure where it stored a figure, printed text where
it stored printed text), with nothing new and no error."""

import json
import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
TINY_TRAIN = [
    "data.synthetic.train=4", "data.synthetic.val=2", "data.synthetic.image_size=[48,88]",
    "data.synthetic.label_size=[24,44]", "data.num_workers=0", "data.batch_size=1", "trainer.max_steps=2",
    "trainer.max_epochs=1", "trainer.check_val_every_n_epoch=1", "trainer.progress_bar=false",
    "model.backbone.channels=8", "model.occ_head.channels=8", "model.occ_head.num_blocks=1",
    "model.renderer.rays_per_sample=256",
]


STORED_BUDGET = 300_000  # bytes per stored notebook, outputs included


def stored(name: str) -> nbformat.NotebookNode:
    return nbformat.read(NOTEBOOKS / name, as_version=4)


def run_notebook(name: str, params: dict, monkeypatch) -> nbformat.NotebookNode:
    nb = stored(name)
    monkeypatch.setenv("H3O_NOTEBOOK_PARAMS", json.dumps({"repo_root": str(REPO), **params}))
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "2"))
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    assert_outputs_match_stored(name, nb)
    return nb


def outputs_text(nb) -> str:
    return "\n".join(o.get("text", "") + json.dumps(o.get("data", {}))[:2000] for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def output_kinds(cell) -> list[str]:
    """What a code cell shows, by kind: ``stdout`` for printed text, an error's name, else each output's MIME types
    (one entry per output, so that two figures are two ``image/png``). Text on stderr (warnings, progress) is left
    out: it depends on the settings and is not what the notebook is there to show."""
    kinds = []
    for o in cell.outputs:
        if o.output_type == "stream":
            kinds += ["stdout"] if o.name == "stdout" and "stdout" not in kinds else []
        elif o.output_type == "error":
            kinds.append(f"error {o.ename}")
        else:
            kinds += sorted(o.data)
    return sorted(kinds)


def assert_outputs_match_stored(name: str, fresh) -> None:
    code = [c for c in stored(name).cells if c.cell_type == "code"]
    ran = [c for c in fresh.cells if c.cell_type == "code"]
    assert [c.source for c in ran] == [c.source for c in code]
    assert all(c.execution_count is not None for c in ran), f"{name}: not every cell ran"
    for i, (old, new) in enumerate(zip(code, ran)):
        assert output_kinds(new) == output_kinds(old), (
            f"{name}, code cell {i} ({old.source.splitlines()[0]!r}) now shows {output_kinds(new)} but stored "
            f"{output_kinds(old)}: store the notebook again with python -m h3o.notebooks {name}")


@pytest.mark.parametrize("name", sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")))
def test_notebooks_are_stored_with_their_outputs_and_read_their_parameters(name):
    nb = stored(name)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert "H3O_NOTEBOOK_PARAMS" in code[0].source
    assert all("def " not in c.source and "class " not in c.source for c in code), f"{name} defines logic of its own"
    # one run from top to bottom, every cell with what it showed, figures among them, and no error
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), f"{name} is not stored from one full run"
    kinds = [k for c in code for k in output_kinds(c)]
    assert "image/png" in kinds and not any(k.startswith("error") for k in kinds), (name, kinds)
    assert (NOTEBOOKS / name).stat().st_size < STORED_BUDGET, f"{name} is {(NOTEBOOKS / name).stat().st_size} bytes"
    # where the outputs came from: in the metadata and in the note under the title; no execution timestamps
    meta = nb.metadata["h3o"]
    assert set(meta) == {"code_version", "machine", "params"} and len(meta["code_version"]) == 12
    notes = [c for c in nb.cells if "h3o_stored_outputs" in c.metadata]
    assert len(notes) == 1 and notes[0].cell_type == "markdown" and meta["code_version"] in notes[0].source
    assert nb.cells.index(notes[0]) == 1 and nb.cells[0].cell_type == "markdown"
    assert not any("execution" in c.metadata for c in code), f"{name} stores execution timestamps"


@pytest.fixture(scope="module")
def syn_root(tmp_path_factory) -> str:
    """One tiny synthetic dataset for the training notebooks: the first generates it, the next reuses it."""
    return str(tmp_path_factory.mktemp("notebook_data") / "syn")


def test_quickstart_executes(tmp_path, monkeypatch, syn_root):
    nb = run_notebook("quickstart.ipynb", {"data_root": syn_root, "out_dir": str(tmp_path / "runs"), "overrides": TINY_TRAIN}, monkeypatch)
    viz = tmp_path / "runs" / "quickstart" / "viz"
    assert (tmp_path / "runs" / "quickstart" / "results.json").is_file()
    assert {p.name.split("_", 3)[-1] for p in viz.glob("*.png")} >= {"bev.png", "cameras.png", "rendered.png", "iou.png"}
    assert [p.name for p in (tmp_path / "runs" / "quickstart" / "view").glob("*.html")] == ["syn_val_000000.html"]
    assert "image/png" in outputs_text(nb) and "mIoU" in outputs_text(nb)


def test_heterogeneous_supervision_executes(tmp_path, monkeypatch, syn_root):
    nb = run_notebook("heterogeneous_supervision.ipynb", {"data_root": syn_root, "out_dir": str(tmp_path / "runs"),
                                                         "overrides": TINY_TRAIN, "cameras": [0]}, monkeypatch)
    assert (tmp_path / "runs" / "heterogeneous_supervision" / "viz" / "rendered_vs_labels.png").is_file()
    text = outputs_text(nb)
    assert "'depth'" in text and "'normals'" in text and "'semantics'" in text and "image/png" in text


def test_efficiency_executes(tmp_path, monkeypatch):
    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": {
        "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
        "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
        "occ_head": {"channels": 8, "num_blocks": 1}, "renderer": {"ray_chunk": 512}}}))
    out = tmp_path / "bench"
    nb = run_notebook("efficiency.ipynb", {"conf": [str(conf)], "out_dir": str(out), "bench_args": ["--quick", "--no-isolate"]}, monkeypatch)
    assert json.loads((out / "bench.json").read_text())["name"] == "tiny"
    assert "text/markdown" in outputs_text(nb) and "image/png" in outputs_text(nb)
