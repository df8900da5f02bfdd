"""h3o.sweep across machines: ``--shard K/N`` parts of the run list, publishing the merge of the parts,
the submitit executor, and findings that mark pairs trained by different code."""

import csv
import io
import json
import shutil
from pathlib import Path

import pytest
import yaml

from h3o.core.doc_blocks import blocks_in, markers
from h3o.sweep import main
from h3o.sweeps.plan import Shard, SweepError, in_shard, parse_shard, parse_sweep, plan_runs, shard_runs
from h3o.train.folder import code_version, training_code

REPO = Path(__file__).resolve().parents[1]


def tiny_overrides(root) -> list[str]:
    """conf/synthetic.yaml shrunk to a few seconds of CPU work, in fp32 whatever the CPU."""
    return [
        f"data.root={root}", "data.synthetic.train=4", "data.synthetic.val=2",
        "data.synthetic.image_size=[48,88]", "data.synthetic.label_size=[24,44]", "data.num_workers=0",
        "data.batch_size=1", "trainer.max_steps=2", "trainer.max_epochs=1", "trainer.check_val_every_n_epoch=1",
        "trainer.progress_bar=false", "trainer.precision=32-true", "model.backbone.name=resnet18",
        "model.backbone.channels=8", "model.occ_head.channels=8", "model.occ_head.num_blocks=1",
        "model.renderer.rays_per_sample=256",
    ]


def sweep_data(root, variants: dict, seeds=(0,), **extra) -> dict:
    return {"name": "t", "base": [str(REPO / "conf/synthetic.yaml")], "overrides": tiny_overrides(root),
            "seeds": list(seeds), "variants": variants, **extra}


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """The tiny synthetic dataset of ``tiny_overrides``, generated once for the module."""
    from h3o.data.synthetic import SyntheticConfig, ensure_dataset

    root = tmp_path_factory.mktemp("sharddata") / "syn"
    ensure_dataset(SyntheticConfig(train=4, val=2, image_size=[48, 88], label_size=[24, 44]), root)
    return root


def test_shards_deal_the_seed_major_runs_out_in_turn(tmp_path):
    """Six runs (a, b, c at seeds 0 and 1) in 4 parts: run i goes to part i mod 4 + 1, so part 1 holds
    (a, 0) and (b, 1); every run is in exactly one part, in the planned order, for every N."""
    runs = plan_runs(parse_sweep(sweep_data(tmp_path / "data", {"a": [], "b": [], "c": []}, seeds=(0, 1))), tmp_path / "out")
    order = [(r.variant, r.seed) for r in runs]
    assert order == [("a", 0), ("b", 0), ("c", 0), ("a", 1), ("b", 1), ("c", 1)]
    parts = [[(r.variant, r.seed) for r in shard_runs(runs, Shard(k, 4))] for k in (1, 2, 3, 4)]
    assert parts == [[("a", 0), ("b", 1)], [("b", 0), ("c", 1)], [("c", 0)], [("a", 1)]]
    for n in (1, 2, 3, 6, 8):
        parts = [[(r.variant, r.seed) for r in shard_runs(runs, Shard(k, n))] for k in range(1, n + 1)]
        assert sorted(x for p in parts for x in p) == sorted(order)  # every run once
        assert all(p == [x for x in order if x in p] for p in parts)  # seed-major order kept
    assert shard_runs(runs, None) == runs and all(in_shard(i, None) for i in range(6))


@pytest.mark.parametrize("text, message", [("0/2", "1 <= K <= N"), ("3/2", "got K=3, N=2"), ("1/0", "1 <= K <= N"),
                                           ("2", "expected K/N"), ("a/b", "expected K/N"), ("1/2/3", "expected K/N")])
def test_a_bad_shard_is_refused_with_what_was_expected(text, message):
    with pytest.raises(SweepError, match=message):
        parse_shard(text)


def test_the_command_refuses_a_bad_shard_before_any_run(tmp_path, capsys):
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(sweep_data(tmp_path / "data", {"a": []})))
    assert main([str(f), "--shard", "3/2", "--out", str(tmp_path / "out")]) == 2
    assert "--shard 3/2: expected 1 <= K <= N" in capsys.readouterr().err
    assert parse_shard(" 2/3 ") == Shard(2, 3) and str(Shard(2, 3)) == "2/3"
    assert not (tmp_path / "out").exists()


def _repo(path: Path) -> Path:
    """A repository folder whose docs/SWEEPS.md holds the sweep's table and findings blocks."""
    (path / "docs").mkdir(parents=True)
    (path / "docs" / "SWEEPS.md").write_text("\n".join([*markers("t"), *markers("t", "findings")]) + "\n")
    return path


def _published(repo: Path) -> tuple[list[str], list[str], list[dict]]:
    """The docs' table and findings blocks and the published results.csv less the columns of time and
    memory, which no two trainings share."""
    text = (repo / "docs" / "SWEEPS.md").read_text()
    rows = list(csv.DictReader(io.StringIO((repo / "docs/results/t.csv").read_text())))
    rows = [{k: v for k, v in r.items() if not k.startswith(("train_time_s", "peak_mem"))} for r in rows]
    return blocks_in(text, "t"), blocks_in(text, "t", "findings"), rows


def test_a_sweep_run_in_two_shards_publishes_the_table_of_one_run(tmp_path, tiny_root, monkeypatch):
    """Shard 1/2 trains ``a`` and publishes its record; shard 2/2, in another sweep folder with those records,
    takes ``a`` from its record and trains ``b``; its --publish gives the same table, findings and csv as the
    sweep run unsharded, and so does publishing a folder that merges the two shards' run folders."""
    sweep_file = tmp_path / "t.yaml"
    sweep_file.write_text(yaml.safe_dump(sweep_data(tiny_root, {"a": [], "b": ["model.renderer.rays_per_sample=128"]},
                                                    findings=[{"gain": "b", "over": "a", "label": "fewer rays"}])))
    shared = _repo(tmp_path / "sharded")
    monkeypatch.chdir(shared)
    one, two = tmp_path / "machine1", tmp_path / "machine2"
    assert main([str(sweep_file), "--shard", "1/2", "--out", str(one), "--in-process", "--publish"]) == 0
    assert sorted(p.name for p in (one / "runs").iterdir()) == ["a-seed0"]
    assert main([str(sweep_file), "--shard", "2/2", "--out", str(two), "--in-process", "--publish"]) == 0
    assert sorted(p.name for p in (two / "runs").iterdir()) == ["b-seed0"]  # a came from its record
    assert sorted(p.name for p in (shared / "docs/results/t").iterdir()) == ["a-seed0.json", "b-seed0.json"]
    record = json.loads((shared / "docs/results/t/a-seed0.json").read_text())["results"]  # names the code that trained it
    assert record["training_code"] == training_code() and record["code_version"] == code_version() != training_code()
    runs_csv = {r["variant"]: r for r in csv.DictReader((two / "runs.csv").open())}
    assert runs_csv["a"]["status"] == "skipped" and "from " in runs_csv["a"]["error"] and runs_csv["b"]["status"] == "done"

    merged = tmp_path / "merged"
    for src in (one / "runs" / "a-seed0", two / "runs" / "b-seed0"):
        shutil.copytree(src, merged / "runs" / src.name)
    monkeypatch.chdir(_repo(tmp_path / "from_folders"))
    assert main([str(sweep_file), "--dry-run", "--publish", "--out", str(merged)]) == 0

    monkeypatch.chdir(_repo(tmp_path / "unsharded"))
    assert main([str(sweep_file), "--out", str(tmp_path / "single"), "--in-process", "--publish"]) == 0

    table, findings, rows = _published(tmp_path / "unsharded")
    assert [r["variant"] for r in rows] == ["a", "b"] and [r["seeds_ok"] for r in rows] == ["1", "1"]
    # the two variants are told apart (half the rays per sample), so runs swapped between shards would show
    assert float(rows[0]["rays/depth per update_mean"]) > float(rows[1]["rays/depth per update_mean"]) > 0
    assert findings[0].splitlines()[-1] == "- **fewer rays** (`b` − `a`, mIoU): +0.00 points, 1 of 1 seeds (seed 0 +0.00)."
    assert _published(tmp_path / "sharded") == (table, findings, rows)
    assert _published(tmp_path / "from_folders") == (table, findings, rows)


def test_the_submitit_executor_trains_each_run_as_a_job(tmp_path, tiny_root):
    """submitit's debug cluster runs the jobs here: a run that crashes is failed with its error, the other
    finishes; on the next start the finished run is skipped and only the failed one is submitted again."""
    pytest.importorskip("submitit")
    from h3o.sweeps.execute import run_sweep

    sweep = parse_sweep(sweep_data(tiny_root, {"crash": ["model.num_classes=5"], "ok": []}, executor="submitit",
                                   submitit={"cluster": "debug", "gpus_per_node": 0, "timeout_min": 10}))
    out, log = tmp_path / "out", []
    runs = {r.variant: r for r in run_sweep(sweep, out, log=log.append)}
    assert runs["crash"].status == "failed" and "num_classes" in runs["crash"].error
    assert runs["ok"].status == "done", runs["ok"].error
    assert json.loads((out / "runs/ok-seed0/results.json").read_text())["miou"] == runs["ok"].results["miou"]
    assert "submitted 2 job(s) to submitit (debug)" in log[0]
    assert "| ok | 1/1 |" in (out / "results.md").read_text()
    log.clear()
    runs = {r.variant: r for r in run_sweep(sweep, out, log=log.append)}
    assert runs["ok"].status == "skipped" and runs["crash"].status == "failed"
    assert "submitted 1 job(s)" in log[0]


def test_the_submitit_settings_are_checked_and_passed_to_the_executor():
    from h3o.sweeps.cluster import SubmititConfig, executor_parameters, parse_submitit

    cfg = parse_submitit({"partition": "gpu", "gpus_per_node": 4, "tasks_per_node": 4, "timeout_min": 600,
                          "additional": {"exclusive": True}})
    assert cfg == SubmititConfig(partition="gpu", gpus_per_node=4, tasks_per_node=4, timeout_min=600, additional={"exclusive": True})
    assert executor_parameters(cfg, "h3o-t") == {
        "name": "h3o-t", "timeout_min": 600, "nodes": 1, "gpus_per_node": 4, "tasks_per_node": 4, "cpus_per_task": 8,
        "slurm_partition": "gpu", "slurm_array_parallelism": 64, "slurm_additional_parameters": {"exclusive": True}}
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['partiton'\]"):
        parse_submitit({"partiton": "gpu"})
    with pytest.raises(ValueError, match="gpus_per_node: expected a non-negative integer"):
        parse_submitit({"gpus_per_node": "4"})
    with pytest.raises(ValueError, match="cluster: expected slurm, local or debug"):
        parse_submitit({"cluster": "pbs"})
    with pytest.raises(SweepError, match="executor: expected one of"):
        parse_sweep({"variants": {"a": []}, "executor": "ray"})
    with pytest.raises(SweepError, match="submitit.timeout_min"):
        parse_sweep({"variants": {"a": []}, "submitit": {"timeout_min": -1}})


def test_the_submitit_executor_without_its_package_names_the_extra(tmp_path, monkeypatch):
    """submitit is imported only for its executor; without it the sweep stops before any run, naming the extra."""
    import sys

    from h3o.sweeps.execute import run_sweep

    monkeypatch.setitem(sys.modules, "submitit", None)  # import submitit now raises ImportError
    sweep = parse_sweep(sweep_data(tmp_path / "data", {"a": []}, executor="submitit"))
    with pytest.raises(SweepError, match=r'pip install -e "\.\[cluster\]"'):
        run_sweep(sweep, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_command_takes_the_executor_and_lists_a_shard(tmp_path, capsys, monkeypatch):
    """``--executor`` replaces the file's (here: asked for without submitit, the command stops with exit status 2
    naming the extra); ``--dry-run --shard 2/2`` lists only that part's runs and counts them."""
    import sys

    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(sweep_data(tmp_path / "data", {"a": [], "b": [], "c": []})))
    assert main([str(f), "--dry-run", "--shard", "2/2", "--out", str(tmp_path / "out")]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in listed[:-1]] == ["b"] and listed[-1] == "3 runs, 1 of them in shard 2/2, all configs valid"
    monkeypatch.setitem(sys.modules, "submitit", None)
    assert main([str(f), "--executor", "submitit", "--out", str(tmp_path / "out")]) == 2
    assert 'the submitit executor needs the submitit package, which is not installed: pip install -e ".[cluster]"' in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_training_sources_follow_the_imports_of_the_training_path(tmp_path):
    """A fake package: ``train/run.py`` imports ``model.net`` at its top, ``data.reader`` inside a function and
    ``train.folder`` relatively; ``model/net.py`` imports ``core``; ``viz/page.py`` is imported by nothing that
    trains. The sources are those modules and their packages' ``__init__.py``, and the hash follows them only."""
    import h3o.train.folder as folder

    root = tmp_path / "h3o"
    files = {"__init__.py": "", "train/__init__.py": "", "model/__init__.py": "", "data/__init__.py": "", "viz/__init__.py": "",
             "core.py": "X = 1\n", "train/folder.py": "Y = 2\n", "data/reader.py": "", "viz/page.py": "import h3o.model.net\n",
             "train/run.py": "from h3o.model import net\nfrom .folder import Y\n\ndef fit():\n    import h3o.data.reader\n",
             "model/net.py": "from h3o.core import X\n"}
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    got = [p.relative_to(root).as_posix() for p in folder.training_sources(root)]
    assert got == ["__init__.py", "core.py", "data/__init__.py", "data/reader.py", "model/__init__.py", "model/net.py",
                   "train/__init__.py", "train/folder.py", "train/run.py"]
    real = [p.relative_to(REPO / "h3o").as_posix() for p in folder.training_sources()]
    assert {"train/run.py", "train/folder.py", "model/net.py", "lit/module.py"} <= set(real)
    assert not {"sweep.py", "sweeps/execute.py", "view.py", "bench/measure.py"} & set(real)


def _rec(variant, seed, miou, training=None, version=None):
    results = {"miou": miou, **({"training_code": training} if training else {}), **({"code_version": version} if version else {})}
    return {"variant": variant, "seed": seed, "results": results}


def test_a_pair_trained_by_different_code_is_marked_in_the_findings_and_headlines(tmp_path, monkeypatch):
    """Seed 0: both runs by training code t1 (their package versions differ: a change outside training); seed 1:
    a by t1, b by t2; seed 2: no training code stored, package versions v1 and v2. Seeds 1 and 2 are marked,
    seed 0 is not; the same pairs under one code are not marked at all."""
    from h3o.sweeps import findings
    from h3o.sweeps.findings import code_difference, findings_block, headline_block, headline_findings, read_scores

    assert code_difference({"training_code": "t1", "code_version": "v1"}, {"training_code": "t1", "code_version": "v2"}) is None
    assert code_difference({"training_code": "t1", "code_version": "v1"}, {"training_code": "t2", "code_version": "v1"}) == ("t1", "t2")
    assert code_difference({"training_code": "t1", "code_version": "v1"}, {"code_version": "v2"}) == ("v1", "v2")
    assert code_difference({"code_version": "v1"}, {"code_version": "v1"}) is None
    assert code_difference({}, {"code_version": "v1"}) is None  # older than any code record: nothing to compare

    sweep = parse_sweep({"name": "x", "seeds": [0, 1, 2], "variants": {"a": [], "b": []},
                         "findings": [{"gain": "a", "over": "b", "label": "a over b"}]})
    mixed, same = tmp_path / "mixed", tmp_path / "same"
    for folder, codes in ((mixed, [("t1", "v1", "t1", "v2"), ("t1", "v1", "t2", "v1"), (None, "v1", None, "v2")]),
                          (same, [("t1", "v1", "t1", "v1")] * 3)):
        folder.mkdir()
        for seed, (ta, va, tb, vb) in enumerate(codes):
            (folder / f"a-seed{seed}.json").write_text(json.dumps(_rec("a", seed, 20.0 + seed, ta, va)))
            (folder / f"b-seed{seed}.json").write_text(json.dumps(_rec("b", seed, 18.0, tb, vb)))
    line = findings_block(sweep, read_scores(mixed), "r").splitlines()[-1]
    assert line == ("- **a over b** (`a` − `b`, mIoU): +3.00 ± 1.00 points, 3 of 3 seeds (seed 0 +2.00, seed 1 +3.00, seed 2 +4.00); "
                    "**trained by different code: `t1` vs `t2`** (seed 1); **trained by different code: `v1` vs `v2`** (seed 2).")
    assert findings_block(sweep, read_scores(same), "r").splitlines()[-1] == (
        "- **a over b** (`a` − `b`, mIoU): +3.00 ± 1.00 points, 3 of 3 seeds (seed 0 +2.00, seed 1 +3.00, seed 2 +4.00).")
    monkeypatch.setitem(findings.HEADLINES, "x", [("a", "b", "miou")])
    picked = headline_findings(sweep)
    assert headline_block(sweep, picked, read_scores(mixed), "r").splitlines()[-1] == (
        "| a over b (`a` − `b`, mIoU); **trained by different code: `t1` vs `t2`** (seed 1); "
        "**trained by different code: `v1` vs `v2`** (seed 2) | +3.00 ± 1.00 | 3 of 3 | - |")
    assert headline_block(sweep, picked, read_scores(same), "r").splitlines()[-1] == "| a over b (`a` − `b`, mIoU) | +3.00 ± 1.00 | 3 of 3 | - |"

