"""Every command builds its parser, and answers ``--help``, without torch, Lightning, torchmetrics or ONNX: a command
imports its library once its arguments are parsed (the rule of tests/test_layers.py), so that ``--help`` and a
wrong flag answer at once. Each check runs in a fresh interpreter, whose ``sys.modules`` holds only what the
command itself imported."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

COMMANDS = {  # the module that builds the parser -> what ``python -m`` runs
    "h3o.fit": "h3o.fit",
    "h3o.evaluate": "h3o.evaluate",
    "h3o.sweep": "h3o.sweep",
    "h3o.view": "h3o.view",
    "h3o.oracle": "h3o.oracle",
    "h3o.bench.__main__": "h3o.bench",
    "h3o.export": "h3o.export",
    "h3o.predict": "h3o.predict",
}

HEAVY = ("torch", "lightning", "lightning.pytorch", "pytorch_lightning", "torchmetrics", "onnx", "onnxruntime")
"""Libraries that take seconds to import and that no parser needs."""


def heavy_loaded_after(statements: str) -> tuple[list[str], str]:
    """(the modules of ``HEAVY`` in ``sys.modules`` after running ``statements`` in a fresh interpreter,
    the last line ``statements`` printed)."""
    code = f"{statements}\nimport json, sys\nprint(json.dumps([n for n in {HEAVY!r} if n in sys.modules]))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    return json.loads(lines[-1]), lines[-2] if len(lines) > 1 else ""


def test_the_check_sees_a_heavy_import():
    """The library's metrics are torchmetrics Metrics: importing them shows in the list."""
    loaded, _ = heavy_loaded_after("import h3o.metrics")
    assert "torchmetrics" in loaded


@pytest.mark.parametrize("module", sorted(COMMANDS))
def test_building_a_parser_imports_no_heavy_library(module):
    loaded, usage = heavy_loaded_after(
        f"import importlib\nprint(importlib.import_module({module!r}).build_parser().format_usage().splitlines()[0])")
    assert loaded == [], f"importing {module} and building its parser imports {loaded}"
    assert usage.startswith(f"usage: python -m {COMMANDS[module]} "), usage


@pytest.mark.parametrize("command", sorted(COMMANDS.values()))
def test_help_exits_at_once_with_the_usage(command):
    """``python -m <command> --help`` exits 0 with the usage line; ``-X importtime`` names every module the run
    imported, none of them heavy."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", command, "--help"], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith(f"usage: python -m {command} "), proc.stdout[:300]
    imported = {line.rsplit("|", 1)[1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert "argparse" in imported  # the import log was read
    assert sorted(imported & set(HEAVY)) == [], f"{command} --help imports {sorted(imported & set(HEAVY))}"
