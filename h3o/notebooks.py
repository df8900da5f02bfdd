"""Store the notebooks with their outputs: ``python -m h3o.notebooks [NAME ...]`` re-executes every notebook
under ``notebooks/`` (or the named ones) with the parameters its stored outputs should show and writes it back
with those outputs, so that a reader on GitHub sees the tables and figures without running anything.

The notebooks run in a scratch folder emptied first (``runs/stored_notebooks/``: their synthetic data, training
runs and full-size pictures), on the parameters of ``STORED`` given through ``H3O_NOTEBOOK_PARAMS``. The stored
figures are scaled down and reduced to a palette so that a notebook stays small, text on stderr is left out
(progress bars, library warnings: noise to a reader, and different at every run); volatile metadata (execution
timestamps) is not recorded, so a rerun on the same code changes only what the computation changes. The
notebook's metadata (``h3o``) and a generated note under its title say which parameters, code version
(``h3o.train.folder.code_version``) and machine produced the outputs. ``tests/test_notebooks.py`` checks that
the stored outputs still match what the code produces, in kind. Run with ``OMP_NUM_THREADS`` set to the
threads you mean to use (the note records it).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
SCRATCH = "runs/stored_notebooks"  # relative to the repository root, as the notebooks' own paths are
NOTE_KEY = "h3o_stored_outputs"  # marks the generated note cell in its cell metadata
FIGURE_WIDTH = 900  # px: a wider stored figure is scaled down to this width
FIGURE_COLOURS = 64  # stored figures are reduced to a palette of this many colours


STORED = {
    # name: (parameters on top of the first code cell's defaults, what a reader should know about the outputs).
    # Every path lies under SCRATCH, which is emptied first so that nothing is reused from an earlier run.
    "quickstart.ipynb": (
        {"data_root": f"{SCRATCH}/data", "out_dir": SCRATCH},
        "a short CPU training, so the scores and pictures are those of a barely trained model"),
    "heterogeneous_supervision.ipynb": (
        {"data_root": f"{SCRATCH}/data", "out_dir": SCRATCH},
        "a short CPU training, so the rendered maps are those of a barely trained model"),
    "efficiency.ipynb": (
        {"conf": ["conf/synthetic.yaml"], "out_dir": f"{SCRATCH}/bench"},
        "the CPU demo model measured on a CPU, not the paper's model on a GPU: "
        "give conf=[\"conf/occ3d_nuscenes.yaml\"] and --device cuda for the paper's table"),
}


def machine() -> str:
    """The CPU, its cores and the threads the kernel may use, and the Python and torch versions."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    return (f"{cpu}, {os.cpu_count()} cores, OMP_NUM_THREADS={threads}, {platform.system()}, "
            f"Python {platform.python_version()}, torch {torch.__version__}")


def shrink_png(data: str) -> str:
    """A base64 PNG at most ``FIGURE_WIDTH`` px wide with a ``FIGURE_COLOURS`` palette, or ``data`` if not smaller."""
    from PIL import Image

    img = Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")
    if img.width > FIGURE_WIDTH:
        img = img.resize((FIGURE_WIDTH, round(img.height * FIGURE_WIDTH / img.width)), Image.LANCZOS)
    buf = io.BytesIO()
    img.quantize(FIGURE_COLOURS, method=Image.Quantize.MEDIANCUT).save(buf, format="png", optimize=True)
    small = base64.b64encode(buf.getvalue()).decode()
    return small if len(small) < len(data.replace("\n", "")) else data


def printed(outputs: list) -> list:
    """``outputs`` without the text on stderr (progress bars, library warnings), each run of printed text joined
    into one output and every line cut to what follows its last carriage return (what a terminal would show)."""
    kept = []
    for out in outputs:
        if out.get("output_type") != "stream":
            kept.append(out)
        elif out["name"] == "stdout":
            if kept and kept[-1].get("output_type") == "stream":
                kept[-1]["text"] += out["text"]
            else:
                kept.append(out)
    for out in kept:
        if out.get("output_type") == "stream":
            out["text"] = "\n".join(line.rsplit("\r", 1)[-1] for line in out["text"].split("\n"))
    return kept


def note(params: dict, reading: str, provenance: dict) -> str:
    """The markdown under the title that says where the stored outputs came from."""
    shown = ", ".join(f"`{k}={json.dumps(v)}`" for k, v in params.items()) or "none"
    return (f"*Stored outputs: written by `python -m h3o.notebooks` on {provenance['machine']}, from h3o code version "
            f"`{provenance['code_version']}`, with parameters {shown} on top of the first code cell's defaults "
            f"({reading}). Figures are stored at most {FIGURE_WIDTH} px wide in {FIGURE_COLOURS} colours "
            f"(the notebook writes them at full size) and text on stderr (progress bars, warnings) is left out.*")


def execute(name: str, timeout: int) -> tuple[object, float]:
    """Run ``notebooks/<name>`` afresh with its ``STORED`` parameters; the notebook with its outputs and the seconds taken."""
    import nbformat
    from nbclient import NotebookClient

    from h3o.train.folder import code_version

    run_params, reading = STORED[name]

    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nb.cells = [c for c in nb.cells if NOTE_KEY not in c.metadata]
    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
            c.metadata.pop("execution", None)
    env_before = os.environ.get("H3O_NOTEBOOK_PARAMS")
    os.environ["H3O_NOTEBOOK_PARAMS"] = json.dumps(run_params)
    t0 = time.perf_counter()
    try:
        NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                       resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    finally:
        if env_before is None:
            os.environ.pop("H3O_NOTEBOOK_PARAMS")
        else:
            os.environ["H3O_NOTEBOOK_PARAMS"] = env_before
    seconds = time.perf_counter() - t0

    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs = printed(c.outputs)
        for out in c.get("outputs", []):
            if "image/png" in out.get("data", {}):
                out["data"]["image/png"] = shrink_png(out["data"]["image/png"])
    provenance = {"code_version": code_version(), "machine": machine(), "params": run_params}
    nb.metadata["h3o"] = provenance
    title = next(i for i, c in enumerate(nb.cells) if c.cell_type == "markdown")
    cell = nbformat.v4.new_markdown_cell(note(run_params, reading, provenance), metadata={NOTE_KEY: True})
    cell.id = "stored-outputs-note"  # a fixed id: a random one would change at every rerun
    nb.cells.insert(title + 1, cell)
    return nb, seconds


def store(nb, path: Path) -> None:
    """Write ``nb`` to ``path`` atomically: a temporary file beside it, then a rename."""
    import nbformat

    mode = path.stat().st_mode & 0o777 if path.exists() else 0o644
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            nbformat.write(nb, f)
        os.chmod(tmp, mode)  # mkstemp's file is private to its owner
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m h3o.notebooks", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", metavar="NAME", help=f"notebooks to store (default: all of {', '.join(STORED)})")
    p.add_argument("--timeout", type=int, default=900, help="seconds one cell may run (default 900)")
    return p


def main(argv=None) -> list[Path]:
    args = build_parser().parse_args(argv)
    names = args.names or list(STORED)
    unknown = [n for n in names if n not in STORED]
    if unknown:
        sys.exit(f"unknown notebook(s) {unknown}; known: {list(STORED)}")
    shutil.rmtree(REPO / SCRATCH, ignore_errors=True)
    written = []
    for name in names:
        nb, seconds = execute(name, args.timeout)
        path = NOTEBOOKS / name
        store(nb, path)
        print(f"{path.relative_to(REPO)}: {seconds:.0f} s, {path.stat().st_size / 1e3:.0f} kB", flush=True)
        written.append(path)
    return written


if __name__ == "__main__":
    main()
