"""The sweep summaries in docs/ and README.md's short tables are the generator's output for the checked-in results:
``h3o.sweeps.publish.summary_block`` of ``docs/results/<name>.csv``, between the ``sweep:<name>`` markers, and the
findings (``findings:<name>``, and README.md's ``headline:<name>``) from the records of ``docs/results/<name>/``."""

import re
from pathlib import Path

import pytest

from h3o.core.doc_blocks import blocks_in, markers, replace_block
from h3o.sweeps.publish import publish, summary_block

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
    assert (tmp_path / "docs" / "results" / "x.csv").read_text() == CSV and len(written) == 2
    assert (tmp_path / "README.md").read_text() == text  # the README shows no sweep table
    assert blocks_in((tmp_path / "docs" / "SWEEPS.md").read_text(), "x") == [summary_block(CSV, "results/x.csv")]
    publish(tmp_path / "r.csv", "x", tmp_path, targets=("README.md",))
    assert blocks_in((tmp_path / "README.md").read_text(), "x") == [summary_block(CSV, "docs/results/x.csv")]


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


def _oracle_record(stem_miou, nb=0, rays=1024, dense=False, reads=None, placed=False):
    aux = {"depth": {}, "semantics_dense" if dense else "semantics": {}, "normals": {}}
    model = {"aux": aux, **({"renderer": {"interpolation": reads}} if reads else {})}
    return {"scenes": [{"token": f"t{i}", "miou": m} for i, m in enumerate(stem_miou)], "miou_mean": sum(stem_miou) / len(stem_miou),
            "steps": 0 if placed else 300, "lr": 0.0 if placed else 1.0, "rays_per_sample": 0 if placed else rays,
            "neighbour_views": nb, "scenes_asked": 4, **({"method": "placement"} if placed else {}),
            "settings": {"config": {"model": model}}}


def test_oracle_table_known_answer(tmp_path):
    from h3o.eval.oracle_report import KIND, NAME, oracle_table, publish_oracle

    lines = oracle_table([("b_dense", _oracle_record([5.0, 7.0, 6.0, 4.0], dense=True, reads="nearest")),
                          ("a_all", _oracle_record([9.5, 3.25], rays=0, nb=6)),
                          ("c_placed", {**_oracle_record([40.0, 30.0, 20.0, 10.0], nb=6, placed=True),
                                        "pooled": {"miou": 27.5, "geo_iou": 41.84, "geo_precision": 98.0, "geo_recall": 42.25,
                                                   "class_acc_hits": 96.04, "scenes": 4}})], "results/oracle").splitlines()
    assert lines[6] == ("| a_all | depth, LiDAR 2D semantics, normals | every labelled pixel | trilinear | 6 | 300 × 1 | 2 of 4 | 6.38 | "
                        "- | - | - | 9.50 / 3.25 |")
    assert lines[7] == ("| b_dense | depth, dense 2D semantics, normals | 1024 | nearest | 0 | 300 × 1 | 4 | 5.50 | - | - | - | "
                        "5.00 / 7.00 / 6.00 / 4.00 |")
    assert lines[8] == ("| c_placed | none: LiDAR 2D labels placed in their voxels | every LiDAR label pixel | - | 6 | placed | 4 | 25.00 | "
                        "27.50 | 41.8 (98.0 / 42.2) | 96.0 % | 40.00 / 30.00 / 20.00 / 10.00 |")
    begin, end = markers(NAME, KIND)
    (tmp_path / "docs" / "results" / "oracle").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "oracle" / "x.json").write_text(__import__("json").dumps(_oracle_record([1.0])))
    (tmp_path / "docs" / "SWEEPS.md").write_text(f"a\n{begin}\nold\n{end}\n")
    assert publish_oracle(tmp_path) == [tmp_path / "docs" / "SWEEPS.md"]
    assert "| x | depth, LiDAR 2D semantics, normals | 1024 |" in (tmp_path / "docs" / "SWEEPS.md").read_text()


def test_docs_oracle_blocks_equal_the_generator_output():
    from h3o.eval.oracle_report import KIND, NAME, RECORDS, oracle_table, read_records

    shown = [f for f in DOCS if blocks_in(f.read_text(), NAME, KIND)]
    assert ROOT / "docs" / "SWEEPS.md" in shown, "docs/SWEEPS.md no longer shows the oracle table"
    records = read_records(ROOT / RECORDS)
    for f in shown:
        source = str(RECORDS) if f.parent == ROOT else "results/oracle"
        for block in blocks_in(f.read_text(), NAME, KIND):
            assert block == oracle_table(records, source), f"{f.name}: the oracle block is not the generator's output; rerun python -m h3o.oracle --publish"


def _findings_sweep(seeds=(0, 1, 2)):
    from h3o.sweeps.plan import parse_sweep

    return parse_sweep({"name": "x", "seeds": list(seeds), "variants": {"a": [], "b": [], "c": []}, "findings": [
        {"gain": "a", "over": "b", "target": 2, "label": "a over b"},
        {"share": "c", "of": "b", "target": 40, "label": "c of b", "metric": "rayiou"},
        {"gain": "c", "over": "a", "label": "c over a"}]})


def _run_record(variant, seed, **results):
    return {"variant": variant, "seed": seed, "results": results}


def test_findings_block_known_answer(tmp_path):
    from h3o.sweeps.findings import findings_block, publish_findings, read_scores

    folder = tmp_path / "docs" / "results" / "x"
    folder.mkdir(parents=True)
    # seed 0: a 20 / b 17 (gain +3), c's RayIoU 10 of b's 40 (25 %); seed 1: a 22 / b 21 (+1), c 14 of 40 (35 %);
    # seed 2: only b finished, so it pairs with nothing
    for name, rec in {"a-seed0": _run_record("a", 0, miou=20.0), "b-seed0": _run_record("b", 0, miou=17.0, rayiou=40.0),
                      "c-seed0": _run_record("c", 0, rayiou=10.0), "a-seed1": _run_record("a", 1, miou=22.0),
                      "b-seed1": _run_record("b", 1, miou=21.0, rayiou=40.0), "c-seed1": _run_record("c", 1, rayiou=14.0),
                      "b-seed2": _run_record("b", 2, miou=30.0, rayiou=10.0)}.items():
        (folder / f"{name}.json").write_text(__import__("json").dumps(rec))
    lines = findings_block(_findings_sweep(), read_scores(folder), "results/x").splitlines()
    assert lines[2] == ("- **a over b** (`a` − `b`, mIoU): +2.00 ± 1.41 points, 2 of 3 seeds "
                        "(seed 0 +3.00, seed 1 +1.00); target ≥ +2.00: met.")
    assert lines[3] == "- **c of b** (`c` / `b`, RayIoU): 30 ± 7 %, 2 of 3 seeds (seed 0 25 %, seed 1 35 %); target ≥ 40 %: missed."
    assert lines[4] == "- **c over a** (`c` − `a`, mIoU): no seed has both runs yet (0 of 3)."
    begin, end = markers("x", "findings")
    (tmp_path / "docs" / "SWEEPS.md").write_text(f"a\n{begin}\nold\n{end}\n")
    (tmp_path / "README.md").write_text(f"a\n{begin}\nold\n{end}\n")
    assert publish_findings(_findings_sweep(), tmp_path) == [tmp_path / "docs" / "SWEEPS.md"]  # no HEADLINES for 'x'
    assert blocks_in((tmp_path / "docs" / "SWEEPS.md").read_text(), "x", "findings")[0].splitlines()[2] == lines[2]
    assert blocks_in((tmp_path / "README.md").read_text(), "x", "findings") == ["old"]  # README shows no findings block


def test_headline_block_known_answer(tmp_path, monkeypatch):
    """README.md's short table: the findings HEADLINES names, in its order, from the same records; a name that
    matches no finding is an error."""
    from h3o.sweeps import findings
    from h3o.sweeps.findings import HEADLINE_KIND, headline_block, headline_findings, publish_findings, read_scores

    folder = tmp_path / "docs" / "results" / "x"
    folder.mkdir(parents=True)
    for name, rec in {"a-seed0": _run_record("a", 0, miou=20.0), "b-seed0": _run_record("b", 0, miou=17.0, rayiou=40.0),
                      "c-seed0": _run_record("c", 0, rayiou=10.0), "a-seed1": _run_record("a", 1, miou=22.0),
                      "b-seed1": _run_record("b", 1, miou=21.0, rayiou=40.0), "c-seed1": _run_record("c", 1, rayiou=14.0)}.items():
        (folder / f"{name}.json").write_text(__import__("json").dumps(rec))
    sweep = _findings_sweep()
    monkeypatch.setitem(findings.HEADLINES, "x", [("c", "b", "rayiou"), ("a", "b", "miou"), ("c", "a", "miou")])
    picked = headline_findings(sweep)
    assert [f.label for f in picked] == ["c of b", "a over b", "c over a"]
    lines = headline_block(sweep, picked, read_scores(folder), "docs/results/x").splitlines()
    assert lines[2:] == ["| comparison | mean ± std | seeds | target |", "|---|---|---|---|",
                         "| c of b (`c` / `b`, RayIoU) | 30 ± 7 % | 2 of 3 | ≥ 40 %: missed |",
                         "| a over b (`a` − `b`, mIoU) | +2.00 ± 1.41 | 2 of 3 | ≥ +2.00: met |",
                         "| c over a (`c` − `a`, mIoU) | - | 0 of 3 | - |"]
    begin, end = markers("x", HEADLINE_KIND)
    (tmp_path / "README.md").write_text(f"a\n{begin}\nold\n{end}\n")
    assert publish_findings(sweep, tmp_path) == [tmp_path / "README.md"]
    assert blocks_in((tmp_path / "README.md").read_text(), "x", HEADLINE_KIND) == [
        headline_block(sweep, picked, read_scores(folder), "docs/results/x")]
    monkeypatch.setitem(findings.HEADLINES, "x", [("a", "c", "miou")])
    with pytest.raises(ValueError, match=r"HEADLINES names \(a, c, miou\), which matches 0"):
        headline_findings(sweep)


def test_readme_headline_blocks_equal_the_generator_output():
    """Each sweep HEADLINES names has its one block in README.md, the generator's output for its checked-in
    records, and no other page holds one."""
    from h3o.sweeps.findings import HEADLINE_KIND, HEADLINES, headline_block, headline_findings, read_scores
    from h3o.sweeps.plan import load_sweep

    readme = (ROOT / "README.md").read_text()
    shown = set(re.findall(rf"<!-- {HEADLINE_KIND}:([\w.-]+) begin -->", readme))
    assert shown == set(HEADLINES), f"README.md shows headline blocks {sorted(shown)}, HEADLINES names {sorted(HEADLINES)}"
    for name in HEADLINES:
        sweep = load_sweep(ROOT / "conf" / "sweeps" / f"{name}.yaml")
        block = headline_block(sweep, headline_findings(sweep), read_scores(ROOT / "docs" / "results" / name), f"docs/results/{name}")
        assert blocks_in(readme, name, HEADLINE_KIND) == [block], (
            f"README.md: the headline:{name} block is not the generator's output; rerun python -m h3o.sweep conf/sweeps/{name}.yaml --dry-run --publish")
    for f in DOCS[1:]:
        assert not re.search(rf"^<!-- {HEADLINE_KIND}:[\w.-]+ begin -->", f.read_text(), re.MULTILINE), (
            f"{f.name} holds a headline block, which only README.md shows")


def test_findings_name_variants_of_the_sweep():
    from h3o.sweeps.plan import SweepError, parse_sweep

    base = {"variants": {"a": [], "b": []}}
    with pytest.raises(SweepError, match=r"findings\[0\].over: 'z' is not a variant"):
        parse_sweep({**base, "findings": [{"gain": "a", "over": "z", "label": "l"}]})
    with pytest.raises(SweepError, match=r"findings\[0\]: name exactly one of"):
        parse_sweep({**base, "findings": [{"gain": "a", "share": "b", "over": "b", "label": "l"}]})
    with pytest.raises(SweepError, match=r"findings\[0\]: a 'share' needs 'of'"):
        parse_sweep({**base, "findings": [{"share": "a", "label": "l"}]})
    with pytest.raises(SweepError, match=r"findings\[0\].target: expected a number"):
        parse_sweep({**base, "findings": [{"gain": "a", "over": "b", "label": "l", "target": "2"}]})
    with pytest.raises(SweepError, match=r"findings\[0\].metric: 'car' is not one of"):
        parse_sweep({**base, "findings": [{"gain": "a", "over": "b", "label": "l", "metric": "car"}]})
    assert parse_sweep({**base, "findings": [{"gain": "a", "over": "b", "label": "l", "metric": "iou_car"}]}).findings[0].metric == "iou_car"


def test_a_finding_on_one_class_reads_its_iou():
    """``iou_<class>`` pairs the runs' per-class IoUs: car 30 against 25 on seed 0, 34 against 27 on seed 1;
    a class no run names is an error, not an empty line."""
    from h3o.sweeps.findings import paired_values
    from h3o.sweeps.plan import Finding

    scores = {("a", 0): {"miou": 1.0, "per_class_iou": {"car": 30.0}}, ("b", 0): {"per_class_iou": {"car": 25.0}},
              ("a", 1): {"per_class_iou": {"car": 34.0}}, ("b", 1): {"per_class_iou": {"car": 27.0}}}
    assert paired_values(Finding("gain", "a", "b", "l", "iou_car"), scores, [0, 1, 2]) == [(0, 5.0), (1, 7.0)]
    with pytest.raises(ValueError, match="no class 'cat'"):
        paired_values(Finding("gain", "a", "b", "l", "iou_cat"), scores, [0])


def test_a_finding_over_the_shared_classes_leaves_out_a_class_one_run_does_not_score():
    """``miou_shared``: seed 0, a scores car 40, bus NaN (none predicted, none in the GT), road 80; b car 34, bus 0,
    road 82: over car and road a 60 against b 58, +2 (the plain mIoU says 60 against 38.67); seed 1 shares no class."""
    from h3o.sweeps.findings import paired_values, shared_mious
    from h3o.sweeps.plan import Finding

    a0 = {"miou": 60.0, "per_class_iou": {"car": 40.0, "bus": float("nan"), "road": 80.0}}
    b0 = {"miou": 116 / 3, "per_class_iou": {"car": 34.0, "bus": 0.0, "road": 82.0}}
    assert shared_mious(a0, b0) == (60.0, 58.0)
    scores = {("a", 0): a0, ("b", 0): b0, ("a", 1): {"per_class_iou": {"car": float("nan")}}, ("b", 1): {"per_class_iou": {"car": 3.0}}}
    assert paired_values(Finding("gain", "a", "b", "l", "miou_shared"), scores, [0, 1, 2]) == [(0, 2.0)]
    assert paired_values(Finding("gain", "a", "b", "l", "miou"), scores, [0]) == [(0, pytest.approx(60 - 116 / 3))]


def test_docs_findings_blocks_equal_the_generator_output():
    from h3o.sweeps.findings import KIND, findings_block, read_scores
    from h3o.sweeps.plan import load_sweep

    names = {m for f in DOCS for m in re.findall(rf"<!-- {KIND}:([\w.-]+) begin -->", f.read_text())}
    for name in names:
        sweep = load_sweep(ROOT / "conf" / "sweeps" / f"{name}.yaml")
        scores = read_scores(ROOT / "docs" / "results" / name)
        for f in DOCS:
            source = f"docs/results/{name}" if f.parent == ROOT else f"results/{name}"
            for block in blocks_in(f.read_text(), name, KIND):
                assert block == findings_block(sweep, scores, source), (
                    f"{f.name}: the findings:{name} block is not the generator's output; rerun python -m h3o.sweep conf/sweeps/{name}.yaml --dry-run --publish")
