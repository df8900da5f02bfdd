"""h3o.sweep: validation before any run, failures recorded, finished runs skipped, resume, statistics."""

import csv
import json
import math
from pathlib import Path

import pytest

from h3o.sweep import main
from h3o.sweeps.execute import run_sweep, stale_keys
from h3o.sweeps.plan import Run, Sweep, SweepError, load_sweep, parse_sweep, plan_runs, run_name
from h3o.sweeps.records import find_any_record, find_record, make_record, records_dir, write_records
from h3o.sweeps.stats import aggregate, mean_std
from h3o.sweeps.tables import markdown_table
from h3o.train.folder import code_version

REPO = Path(__file__).resolve().parents[1]


def tiny_overrides(root) -> list[str]:
    """conf/synthetic.yaml shrunk to a few seconds of CPU work."""
    return [
        f"data.root={root}", "data.synthetic.train=4", "data.synthetic.val=2",
        "data.synthetic.image_size=[48,88]", "data.synthetic.label_size=[24,44]", "data.num_workers=0",
        "data.batch_size=1", "trainer.max_steps=2", "trainer.max_epochs=1", "trainer.check_val_every_n_epoch=1",
        "trainer.progress_bar=false", "model.backbone.name=resnet18", "model.backbone.channels=8",
        "model.occ_head.channels=8", "model.occ_head.num_blocks=1", "model.renderer.rays_per_sample=256",
    ]


def tiny_sweep(root, variants: dict, seeds=(0,)) -> Sweep:
    return parse_sweep({"name": "t", "base": [str(REPO / "conf/synthetic.yaml")], "overrides": tiny_overrides(root),
                        "seeds": list(seeds), "variants": variants})


def test_every_shipped_sweep_file_validates(tmp_path):
    """Every variant's config loads (at the file's first seed: the seeds differ in ``seed`` only), and every
    published run record still describes the run its sweep file plans now: a change to a shared config
    (``conf/synthetic.yaml``, a schema default) would otherwise drop records from ``--publish`` silently, and
    the next sweep would train them again. Each sweep pins what its records trained with where the demo moved on."""
    from dataclasses import replace

    from omegaconf import OmegaConf

    from h3o.sweeps.records import config_stale

    files = sorted((REPO / "conf/sweeps").glob("*.yaml"))
    assert {f.stem for f in files} >= {"aux_ablation", "step_ablation", "heterogeneous", "label_efficiency"}
    checked = 0
    for f in files:
        sweep = load_sweep(f)
        records = records_dir(REPO, sweep.name)
        # A record is checked against the plan of the precision it trained in (a sweep's trainer.by_precision
        # sizes its runs per CPU kind), whatever this machine's own precision is.
        trained_in = {}
        for path in sorted(records.glob("*.json")) if records.is_dir() else []:
            trained_in.setdefault(json.loads(path.read_text()).get("precision"), set()).add(path.name)
        for precision in sorted(trained_in.keys() - {None}) or ["32-true"]:
            runs = plan_runs(replace(sweep, seeds=sweep.seeds[:1]), tmp_path / f.stem, auto_precision=precision)
            assert len(runs) == len(sweep.variants) >= 2 and len({r.run_dir for r in runs}) == len(runs)
            for run in runs:
                plain = OmegaConf.to_container(run.cfg, resolve=True)
                for seed in sweep.seeds:
                    path = records / f"{run_name(run.variant, seed)}.json"
                    if path.name in trained_in.get(precision, ()):
                        planned = {**plain, "seed": seed}
                        stale = config_stale(json.loads(path.read_text())["config"], planned)
                        assert not stale, f"{path.relative_to(REPO)} ({precision}) no longer matches {f.name}: {stale[:5]}"
                        checked += 1
    assert checked >= 150  # the published sweeps hold 183 records


def test_runs_are_planned_seed_major(tmp_path):
    """Every variant at the first seed before any at the next: a sweep stopped part-way has compared
    all variants at the same seeds."""
    runs = plan_runs(tiny_sweep(tmp_path / "data", {"a": [], "b": ["model.aux.depth.weight=0.1"]}, seeds=(3, 1)),
                     tmp_path / "out")
    assert [(r.variant, r.seed) for r in runs] == [("a", 3), ("b", 3), ("a", 1), ("b", 1)]
    assert [r.cfg.seed for r in runs] == [3, 3, 1, 1] and runs[1].run_dir.name == "b-seed3"


def test_a_run_copied_under_another_name_is_not_stale(tmp_path):
    """Name and out_dir only say where a run's files go: the same training config under another
    sweep's name counts as done; any training key that differs is named."""
    from omegaconf import OmegaConf

    a, b = plan_runs(tiny_sweep(tmp_path / "data", {"a": [], "b": ["model.aux.depth.weight=0.1"]}), tmp_path / "out")
    run_dir = tmp_path / "copied"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(a.cfg))
    renamed = OmegaConf.merge(a.cfg, {"name": "elsewhere-seed0", "out_dir": str(tmp_path / "other"),
                                      "data": {"num_workers": 2, "cache_mib": 100},
                                      "trainer": {"progress_bar": True, "by_precision": {"32-true": {"max_epochs": 9}}}})
    assert stale_keys(run_dir, renamed) == []  # nor how its data is fed
    assert stale_keys(run_dir, b.cfg) == ["model.aux.depth.weight"]


def test_a_finished_run_of_other_code_is_reused_with_a_note(tmp_path):
    """Configs decide what a run is; a result written by other code (or before results.json named its
    code) is still reused, but the sweep says so in its log, runs.csv and results.md."""
    import json

    from omegaconf import OmegaConf

    from h3o.sweeps.execute import execute_run
    from h3o.sweeps.tables import runs_csv

    sweep = tiny_sweep(tmp_path / "data", {"a": [], "b": []})
    runs = plan_runs(sweep, tmp_path / "out")
    for run, code in zip(runs, ("0123456789ab", None)):
        run.run_dir.mkdir(parents=True)
        (run.run_dir / "config.yaml").write_text(OmegaConf.to_yaml(run.cfg))
        (run.run_dir / "results.json").write_text(json.dumps({"miou": 10.0} | ({"code_version": code} if code else {})))
        execute_run(run, isolate=False)
    assert [r.status for r in runs] == ["skipped", "skipped"]
    assert runs[0].error == f"trained on code 0123456789ab, now {code_version()}"
    assert runs[1].error == f"trained on code unknown, now {code_version()}"
    assert "0123456789ab" in runs_csv(runs)
    md = markdown_table(sweep, aggregate(runs))
    assert f"`0123456789ab`, `unknown`; the code now is `{code_version()}`" in md


def test_code_version_follows_the_sources(tmp_path, monkeypatch):
    import h3o.train.folder

    v = code_version()
    assert len(v) == 12 and int(v, 16) >= 0 and code_version() == v
    fake = tmp_path / "h3o"
    (fake / "sub").mkdir(parents=True)
    (fake / "train").mkdir()
    (fake / "train" / "folder.py").write_text("a = 1\n")
    (fake / "sub" / "m.py").write_text("b = 2\n")
    monkeypatch.setattr(h3o.train.folder, "__file__", str(fake / "train" / "folder.py"))
    h3o.train.folder.code_version.cache_clear()
    try:
        first = h3o.train.folder.code_version()
        (fake / "notes.md").write_text("docs do not count")
        h3o.train.folder.code_version.cache_clear()
        assert h3o.train.folder.code_version() == first
        (fake / "sub" / "m.py").write_text("b = 3\n")
        h3o.train.folder.code_version.cache_clear()
        assert h3o.train.folder.code_version() != first
    finally:
        h3o.train.folder.code_version.cache_clear()


def test_unknown_key_fails_before_any_run_naming_variant_and_key(tmp_path):
    sweep = tiny_sweep(tmp_path / "data", {"good": [], "typo": ["model.aux.dpeth.weight=0.1"]})
    with pytest.raises(SweepError) as e:
        run_sweep(sweep, tmp_path / "out", isolate=False)
    assert "variant 'typo'" in str(e.value) and "dpeth" in str(e.value)
    assert "good" not in str(e.value)
    assert not (tmp_path / "out").exists() and not (tmp_path / "data").exists()


def test_missing_config_file_names_variant(tmp_path):
    sweep = tiny_sweep(tmp_path / "data", {"v": {"conf": ["conf/experiments/no_such.yaml"]}})
    with pytest.raises(SweepError, match=r"variant 'v'.*no_such.yaml"):
        plan_runs(sweep, tmp_path / "out")


def test_bad_sweep_structure_is_named():
    with pytest.raises(SweepError, match="seedz"):
        parse_sweep({"seedz": [0], "variants": {"a": []}})
    with pytest.raises(SweepError, match="variant 'a'.*overide"):
        parse_sweep({"variants": {"a": {"overide": []}}})
    with pytest.raises(SweepError, match="repeats"):
        parse_sweep({"seeds": [1, 1], "variants": {"a": []}})


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """The tiny synthetic dataset of ``tiny_overrides``, generated once for the module."""
    from h3o.data.synthetic import SyntheticConfig, ensure_dataset

    root = tmp_path_factory.mktemp("sweepdata") / "syn"
    ensure_dataset(SyntheticConfig(train=4, val=2, image_size=[48, 88], label_size=[24, 44]), root)
    return root


def test_sweep_records_failure_goes_on_skips_finished_and_resumes(tmp_path, tiny_root):
    # 'crash' passes config validation but fails when the run starts (a class count unlike the
    # dataset's), and comes first: the sweep must go on to 'ok'.
    sweep = tiny_sweep(tiny_root, {"crash": ["model.num_classes=5"], "ok": []})
    out = tmp_path / "out"
    runs = run_sweep(sweep, out, isolate=False, log=lambda *_: None)
    status = {r.variant: r for r in runs}
    assert status["crash"].status == "failed" and "num_classes" in status["crash"].error
    assert status["ok"].status == "done", status["ok"].error
    ok_dir = out / "runs" / "ok-seed0"
    assert (ok_dir / "results.json").is_file() and (ok_dir / "config.yaml").is_file()
    md = (out / "results.md").read_text()
    assert "| crash | 0/1 |" in md and "| ok | 1/1 |" in md and "num_classes" in md
    rows = {r["variant"]: r for r in csv.DictReader((out / "results.csv").open())}
    assert rows["ok"]["seeds_ok"] == "1" and rows["crash"]["seeds_ok"] == "0" and "num_classes" in rows["crash"]["failed"]
    assert float(rows["ok"]["miou_mean"]) == pytest.approx(status["ok"].results["miou"], rel=1e-5)
    assert status["ok"].results["code_version"] == code_version() and f"`{code_version()}` (now)" in md

    # Rerun: the finished run is skipped without retraining (its files stay untouched).
    ckpt = ok_dir / "checkpoints" / "last.ckpt"
    stamps = {p: p.stat().st_mtime_ns for p in (ckpt, ok_dir / "results.json")}
    runs = run_sweep(sweep, out, isolate=False, log=lambda *_: None)
    assert {r.variant: r.status for r in runs} == {"crash": "failed", "ok": "skipped"}
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps

    # The same run name with other settings is not silently reused (nor retrained over).
    changed = tiny_sweep(tiny_root, {"ok": ["trainer.max_steps=3"]})
    runs = run_sweep(changed, out, isolate=False, log=lambda *_: None)
    assert runs[0].status == "failed" and "trainer.max_steps" in runs[0].error
    runs = run_sweep(tiny_sweep(tiny_root, {"ok": ["trainer.max_steps=3"], "crash": ["model.num_classes=5"]}), out,
                     isolate=False, log=lambda *_: None, only=["crash"])  # read, not trained: the same verdict
    assert runs[0].status == "failed" and "trainer.max_steps" in runs[0].error and runs[0].results is None
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps

    # Its published record stands in for it on a machine without the run folder (runs/ is not in git):
    # reused without training, the source named; a record of other settings or precision is not.
    finished = run_sweep(sweep, out, isolate=False, log=lambda *_: None)
    written = write_records(finished, "t", tmp_path / "repo")
    assert [p.name for p in written] == ["ok-seed0.json"] and write_records(finished, "t", tmp_path / "repo") == []
    records = records_dir(tmp_path / "repo", "t")
    elsewhere = run_sweep(sweep, tmp_path / "fresh", isolate=False, log=lambda *_: None, records=records)
    got = {r.variant: r for r in elsewhere}
    assert got["ok"].status == "skipped" and got["ok"].results == status["ok"].results
    assert got["ok"].error.startswith(f"from {records / 'ok-seed0.json'}")
    assert not (tmp_path / "fresh" / "runs" / "ok-seed0").exists() and got["crash"].status == "failed"
    precision = status["ok"].results["device"]["precision"]
    assert find_record(records / "ok-seed0.json", plan_runs(changed, out)[0].cfg, precision)[1].startswith(
        f"record {records / 'ok-seed0.json'} has another config (trainer.max_steps")
    ok_cfg = [r for r in plan_runs(sweep, out) if r.variant == "ok"][0].cfg
    assert find_record(records / "ok-seed0.json", ok_cfg, precision)[0] == status["ok"].results
    other = "bf16-mixed" if precision != "bf16-mixed" else "32-true"  # not this machine's: the test holds on any CPU
    assert find_record(records / "ok-seed0.json", ok_cfg, other)[0] is None
    assert find_record(records / "none.json", ok_cfg, precision) == (None, "")
    (records / "bad.json").write_text("{not json")
    assert "unreadable" in find_record(records / "bad.json", ok_cfg, precision)[1]

    # A run with a checkpoint but no results is resumed (h3o.fit refuses a fresh start there).
    (ok_dir / "results.json").unlink()
    runs = run_sweep(sweep, out, isolate=False, log=lambda *_: None)
    assert {r.variant: r.status for r in runs}["ok"] == "done"
    assert (ok_dir / "results.json").is_file()

    # --only: the other variants are not trained; a finished one is still read into the tables, a
    # missing one stays pending without a folder; a name that is no variant fails before any run.
    stamps = {p: p.stat().st_mtime_ns for p in (ckpt, ok_dir / "results.json")}
    runs = run_sweep(sweep, out, isolate=False, log=lambda *_: None, only=["crash"])
    assert {r.variant: r.status for r in runs} == {"crash": "failed", "ok": "skipped"}
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps and "| ok | 1/1 |" in (out / "results.md").read_text()
    runs = run_sweep(sweep, tmp_path / "only", isolate=False, log=lambda *_: None, only=["crash"])
    assert {r.variant: r.status for r in runs} == {"crash": "failed", "ok": "pending"}
    assert not (tmp_path / "only" / "runs" / "ok-seed0").exists()
    with pytest.raises(SweepError, match="--only: no variant 'okk'.*its variants: crash, ok"):
        run_sweep(sweep, tmp_path / "only", isolate=False, log=lambda *_: None, only=["okk"])


def test_a_run_reuses_another_sweeps_record_of_the_same_config(tmp_path):
    """Configs decide what a run is: without a record of its own, a run takes another sweep's record of the
    same config, seed and precision, and publishing keeps a copy under its own name that names the source."""
    from omegaconf import OmegaConf

    repo, precision = tmp_path / "repo", "32-true"
    run = plan_runs(tiny_sweep(tmp_path / "data", {"mine": []}), tmp_path / "out")[0]
    planned = OmegaConf.to_container(run.cfg, resolve=True)
    results = {"miou": 12.5, "device": {"precision": precision, "name": "cpu"}, "code_version": "x"}
    other = records_dir(repo, "other")
    other.mkdir(parents=True)
    # the same run under another sweep's name and folder; the same config at another seed; not a run record
    (other / "theirs-seed0.json").write_text(json.dumps(make_record(
        "theirs", 0, {**planned, "name": "theirs-seed0", "out_dir": "runs/sweeps/other/runs"}, results)))
    (other / "theirs-seed1.json").write_text(json.dumps(make_record("theirs", 1, {**planned, "seed": 1}, {**results, "miou": 99.0})))
    (repo / "docs" / "results" / "bench").mkdir()
    (repo / "docs" / "results" / "bench" / "x.json").write_text("{}")
    own = records_dir(repo, "t")
    assert find_any_record(own, "mine-seed0", run.cfg, precision) == (results, other / "theirs-seed0.json", "")
    assert find_any_record(own, "mine-seed0", run.cfg, "bf16-mixed")[0] is None
    changed = plan_runs(tiny_sweep(tmp_path / "data", {"mine": ["trainer.max_steps=3"]}), tmp_path / "out")[0]
    assert find_any_record(own, "mine-seed0", changed.cfg, precision) == (None, None, "")
    run.results, run.record = results, other / "theirs-seed0.json"
    assert write_records([run], "t", repo) == [own / "mine-seed0.json"]
    copy = json.loads((own / "mine-seed0.json").read_text())
    assert (copy["variant"], copy["seed"], copy["results"]) == ("mine", 0, results)
    assert copy["copied_from"] == "docs/results/other/theirs-seed0.json" and copy["config"]["name"] == "theirs-seed0"
    assert find_any_record(own, "mine-seed0", run.cfg, precision)[1] == own / "mine-seed0.json"  # its own, first
    assert write_records([run], "t", repo) == []


def test_a_key_added_to_the_schema_since_a_record_counts_where_the_run_sets_it(tmp_path):
    """A stored config without ``data.occ_labelled_share`` (written before the key existed) ran with its
    default: it equals a planned run at the default and differs from one that sets another value."""
    from omegaconf import OmegaConf

    from h3o.sweeps.records import config_stale

    plain, mixed = (plan_runs(tiny_sweep(tmp_path / "data", {"v": extra}), tmp_path / "out")[0].cfg
                    for extra in ([], ["data.occ_labelled_share=0.5"]))
    stored = OmegaConf.to_container(plain, resolve=True)
    del stored["data"]["occ_labelled_share"]
    assert config_stale(stored, plain) == []
    assert config_stale(stored, mixed) == ["data.occ_labelled_share"]
    del stored["data"]  # a whole section the record lacks: its keys at their defaults
    assert "data.occ_labelled_share" in config_stale(stored, mixed) and "data.occ_labelled_share" not in config_stale(stored, plain)


def test_a_key_added_inside_a_section_that_is_off_by_default(tmp_path):
    """``model.aux.semantics_dense`` is None in the schema: a record that ran it before its ``target`` key
    existed ran with that key's default, so it equals a planned run at the default and differs from one that
    sets another value; a record without the section at all ran without the head, which a planned run that
    turns it on differs from."""
    from omegaconf import OmegaConf

    from h3o.sweeps.records import config_stale

    dense = ["model.aux.semantics_dense.weight=0.05"]
    plain, vox, off = (plan_runs(tiny_sweep(tmp_path / "data", {"v": extra}), tmp_path / "out")[0].cfg
                       for extra in (dense, dense + ["model.aux.semantics_dense.target=voxel_entry"], []))
    stored = OmegaConf.to_container(plain, resolve=True)
    del stored["model"]["aux"]["semantics_dense"]["target"]
    assert config_stale(stored, plain) == []
    assert config_stale(stored, vox) == ["model.aux.semantics_dense.target"]
    del stored["model"]["aux"]["semantics_dense"]
    assert config_stale(stored, off) == []
    assert config_stale(stored, plain) == ["model.aux.semantics_dense"]
    disabled = plan_runs(tiny_sweep(tmp_path / "data", {"v": dense + ["model.aux.semantics_dense.enabled=false"]}),
                         tmp_path / "out2")[0].cfg
    assert config_stale(stored, disabled) == []  # given but switched off: the same run as without the head


def test_child_process_failure_is_recorded_with_its_error(tmp_path, tiny_root):
    # The default isolated mode: the run's error crosses the process boundary into the table.
    sweep = tiny_sweep(tiny_root, {"mismatch": ["model.num_classes=5"]})
    runs = run_sweep(sweep, tmp_path / "out", isolate=True, log=lambda *_: None)
    assert runs[0].status == "failed"
    assert "num_classes=5" in runs[0].error and "SystemExit" in runs[0].error
    assert "mismatch seed 0: SystemExit" in (tmp_path / "out" / "results.md").read_text()


def _fake_run(variant, seed, miou, car, status="done", error=""):
    res = None if status == "failed" else {
        "miou": miou, "fscore": 50.0, "per_class_iou": {"car": car, "bus": math.nan},
        "train_time_s": 10.0 * (seed + 1), "peak_mem_bytes": 2**20 * 100, "baseline": {"miou": 5.0},
        "skipped_steps": 3 * seed,
    }
    return Run(variant, seed, Path("/x") / run_name(variant, seed), None, status=status, error=error, results=res)


def test_mean_std_known_numbers():
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0, 3)
    m, s, n = mean_std([4.0, None, math.nan])
    assert (m, n) == (4.0, 1) and math.isnan(s)
    assert mean_std([])[2] == 0
    runs = [_fake_run("a", 0, 10.0, 20.0), _fake_run("a", 1, 14.0, 30.0), _fake_run("a", 2, 0, 0, "failed", "boom"),
            _fake_run("b", 0, 7.0, 1.0)]
    rows = {r["variant"]: r for r in aggregate(runs)}
    a = rows["a"]
    assert (a["seeds_ok"], a["seeds_total"], a["failed"]) == (2, 3, [(2, "boom")])
    assert a["metrics"]["miou"][:2] == pytest.approx((12.0, math.sqrt(8.0)))
    assert a["metrics"]["train_time_s"][:2] == pytest.approx((15.0, math.sqrt(50.0)))
    assert a["metrics"]["peak_mem_mib"][0] == pytest.approx(100.0)
    assert a["metrics"]["skipped_steps"][:2] == pytest.approx((1.5, math.sqrt(4.5)))  # seeds 0, 1: 0 and 3 skipped
    assert a["per_class"]["car"][:2] == pytest.approx((25.0, math.sqrt(50.0)))
    assert a["per_class"]["bus"][2] == 0  # absent class: no value, not 0
    md = markdown_table(Sweep("s", [], [], [0, 1, 2], "/x", []), list(rows.values()))
    assert "| a | 2/3 | 12.00 ± 2.83 |" in md
    assert "| b | 1/1 | 7.00 |" in md  # one seed: no std
    assert "| car | 25.00 ± 7.07 | 1.00 |" in md and "| bus | - | - |" in md
    assert "a seed 2: boom" in md
    assert "skipped steps" in md.splitlines()[next(i for i, ln in enumerate(md.splitlines()) if ln.startswith("| variant"))]


def test_cli_dry_run_lists_runs_and_rejects_bad_file(tmp_path, capsys):
    assert main([str(REPO / "conf/sweeps/aux_ablation.yaml"), "--dry-run", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "all configs valid" in out and "3d_only" in out and "new" in out
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: [conf/synthetic.yaml]\nvariants:\n  x: [trainer.max_epochz=1]\n")
    assert main([str(bad), "--dry-run"]) == 2
    assert "variant 'x'" in capsys.readouterr().err


def test_label_efficiency_plot_reads_the_sweep_table(tmp_path):
    from h3o.viz.curves import plot, series

    csv_path = tmp_path / "results.csv"
    csv_path.write_text(
        "variant,seeds_ok,seeds_total,miou_mean,miou_std,rayiou_mean,rayiou_std,failed\n"
        "f0_lidar2d,3,3,10.5,1.0,8,0.5,\n"
        "f0.2_3d_only,2,3,15,,12,1,seed 2: boom\n"
        "f0.2_lidar2d,3,3,18,0.8,16,0.2,\n"
        "f1_lidar2d,3,3,25,1.2,27,1.4,\n"
        "f1_3d_only,0,3,,,,,\n"
        "other_variant,3,3,1,1,1,1,\n"
    )
    s = series(csv_path, "miou")
    assert s == {"lidar2d": [(0.0, 10.5, 1.0, 3), (0.2, 18.0, 0.8, 3), (1.0, 25.0, 1.2, 3)], "3d_only": [(0.2, 15.0, 0.0, 2)]}
    data = plot(csv_path, tmp_path / "le.png")
    assert data["rayiou"]["lidar2d"][2] == (1.0, 27.0, 1.4, 3)
    assert (tmp_path / "le.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_bars_plot_every_variant_with_a_finished_seed(tmp_path):
    """``plot: true`` is parsed (a non-bool refused, naming the key); the bars keep the file's order and
    leave out a variant without a finished seed, an unfinished std counting as 0."""
    from h3o.viz.curves import bars, variant_scores

    assert parse_sweep({"variants": {"a": []}, "plot": True}).plot is True
    assert parse_sweep({"variants": {"a": []}}).plot is False
    with pytest.raises(SweepError, match="plot: expected true or false"):
        parse_sweep({"variants": {"a": []}, "plot": "yes"})
    csv_path = tmp_path / "results.csv"
    csv_path.write_text("variant,seeds_ok,seeds_total,miou_mean,miou_std,rayiou_mean,rayiou_std\n"
                        "b_first,3,3,10.5,1.0,8,0.5\nnone_yet,0,3,,,,\na_second,1,3,4,,3,\n")
    assert variant_scores(csv_path, "miou") == [("b_first", 10.5, 1.0, 3), ("a_second", 4.0, 0.0, 1)]
    assert bars(csv_path, tmp_path / "s.png", "s") == tmp_path / "s.png"
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "empty.csv").write_text("variant,seeds_ok,seeds_total,miou_mean,miou_std\nx,0,3,,\n")
    with pytest.raises(ValueError, match="no variant has a finished seed"):
        bars(tmp_path / "empty.csv", tmp_path / "e.png")


def test_label_efficiency_sweep_variants(tmp_path):
    """11 variants on clean labels, 3 at fraction 1 on noisy ones and 4 with half of every batch 3D-labelled:
    3D only has no rendered head (not re-enabled by the base's depth setting), the others render depth to
    the first LiDAR voxel, and the dense ones swap the LiDAR semantics out; the noisy ones read the noisy
    dataset; only the mixed ones set a labelled share, and the batch-4 ones make as many updates (256)."""
    runs = plan_runs(load_sweep(REPO / "conf/sweeps/label_efficiency.yaml"), tmp_path)
    by = {r.variant: r.cfg for r in runs if r.seed == 0}
    assert len(by) == 18 and len(runs) == 54
    mixed = {"f0.05_lidar2d_mix", "f0.2_lidar2d_mix", "f0.05_lidar2d_b4", "f0.2_lidar2d_b4"}
    assert {n for n, c in by.items() if c.data.occ_labelled_share} == mixed
    assert all(by[n].data.occ_labelled_share == 0.5 for n in mixed)
    for name, cfg in by.items():
        aux = cfg.model.aux
        noisy = name.startswith("noisy")
        frac = 1.0 if noisy else float(name.split("_")[0][1:])
        batch = 4 if name.endswith("_b4") else 2
        assert cfg.data.batch_size == batch and cfg.trainer.max_epochs * 128 // batch == 256, name
        assert cfg.data.occ_label_fraction == frac and cfg.trainer.check_val_every_n_epoch == cfg.trainer.max_epochs, name
        assert (cfg.data.synthetic.label_noise > 0) == noisy and (cfg.data.root != "data/synthetic_cpu") == noisy, name
        if name.endswith("3d_only"):
            assert aux.depth is None and aux.semantics is None and aux.normals is None, name
        else:
            assert aux.depth.target == "voxel_entry" and aux.normals is not None, name
            assert (aux.semantics is None) == name.endswith("dense2d") and (aux.semantics_dense is not None) == name.endswith("dense2d"), name


def test_publish_keeps_a_single_runs_record_and_names_what_a_folder_lacks(tmp_path, monkeypatch, capsys):
    """python -m h3o.publish RUN_DIR: the record holds the run's config, results, precision and CPU, under
    docs/results/runs/<folder>.json of the working directory; a folder without results.json is an error naming it."""
    import json

    from h3o.publish import main as publish_main

    run = tmp_path / "runs" / "demo_x"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("seed: 3\nmodel: {num_classes: 18}\n")
    (run / "results.json").write_text(json.dumps({"miou": 26.5, "device": {"precision": "32-true", "name": "AMD EPYC"}}))
    monkeypatch.chdir(tmp_path)
    assert publish_main([str(run)]) == 0
    record = json.loads((tmp_path / "docs" / "results" / "runs" / "demo_x.json").read_text())
    assert record["results"]["miou"] == 26.5 and record["config"]["model"]["num_classes"] == 18
    assert (record["variant"], record["seed"], record["precision"], record["machine"]) == ("demo_x", 3, "32-true", "AMD EPYC")
    (run / "results.json").unlink()
    with pytest.raises(SystemExit) as e:
        publish_main([str(run)])
    assert e.value.code == 2 and str(run / "results.json") in capsys.readouterr().err
