"""The sweep summaries in README.md and docs/ are the generator's output for the checked-in results:
``h3o.sweeps.publish.summary_block`` of ``docs/results/<name>.csv``, between the ``sweep:<name>`` markers."""

import re
from pathlib import Path

import pytest

from h3o.sweeps.publish import blocks_in, markers, publish, replace_block, summary_block

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

CSV = """variant,seeds_ok,seeds_total,miou_mean,miou_std,train_steps_mean,train_steps_std,rays/depth per update_mean,rays/depth per update_std,iou_car_mean,iou_car_std,failed
a,2,3,20.5,1.25,256,0,2048.4,,30,2,
b,1,3,7,,256,,,,,,
"""


def test_summary_block_known_answer():
    block = summary_block(CSV, "results/x.csv")
    lines = block.splitlines()
    assert lines[2] == "| variant | seeds | mIoU | car | updates | rays/depth |"
    assert lines[4] == "| a | 2/3 | 20.50 ± 1.25 | 30.00 ± 2.00 | 256 ± 0 | 2048 |"
    assert lines[5] == "| b | 1/3 | 7.00 | - | 256 | - |"
    with pytest.raises(ValueError, match="no variant"):
        summary_block("variant,seeds_ok\n", "x.csv")


def test_replace_block_round_trip(tmp_path):
    begin, end = markers("x")
    text = f"intro\n{begin}\nold numbers\n{end}\noutro\n"
    new = replace_block(text, "x", "NEW")
    assert new == f"intro\n{begin}\nNEW\n{end}\noutro\n" and blocks_in(new, "x") == ["NEW"]
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text(text)
    (tmp_path / "docs" / "SWEEPS.md").write_text(text)
    (tmp_path / "r.csv").write_text(CSV)
    written = publish(tmp_path / "r.csv", "x", tmp_path)
    assert (tmp_path / "docs" / "results" / "x.csv").read_text() == CSV and len(written) == 3
    assert blocks_in((tmp_path / "README.md").read_text(), "x") == [summary_block(CSV, "docs/results/x.csv")]
    assert blocks_in((tmp_path / "docs" / "SWEEPS.md").read_text(), "x") == [summary_block(CSV, "results/x.csv")]


def test_docs_blocks_equal_the_generator_output():
    names = {m for f in DOCS for m in re.findall(r"<!-- sweep:([\w.-]+) begin -->", f.read_text())}
    for name in names:
        csv_path = ROOT / "docs" / "results" / f"{name}.csv"
        assert csv_path.is_file(), f"a doc shows sweep '{name}' but {csv_path} is not checked in"
        text = csv_path.read_text()
        for f in DOCS:
            source = f"docs/results/{name}.csv" if f.parent == ROOT else f"results/{name}.csv"
            for block in blocks_in(f.read_text(), name):
                assert block == summary_block(text, source), f"{f.name}: the sweep:{name} block is not the generator's output; rerun python -m h3o.sweep ... --publish"
