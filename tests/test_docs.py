"""The user documentation holds current facts a reader can check: no history of how the project was built
(sessions, helpers, issue numbers; README.md, docs/, notebooks/), while saying what is not measured, not
supported or below a goal stays allowed; every number README.md quotes from a results file equals that file;
the test count it gives is the suite's; README.md is a short front page (a line budget and a budget of generated
finding lines); every relative link and image of README.md and docs/*.md resolves (anchors included; README's
into the repository), every ``python -m h3o.X`` command shown in README.md accepts ``--help``, and every
config file named in README.md and docs/ exists."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOC_PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
DIARY_FILES = [README, *sorted((ROOT / "docs").rglob("*.md")), *NOTEBOOKS]

# Words that tell the history of how the project was built rather than the project (case-insensitive).
# Saying what is not measured, not supported, pending or below a goal is a current fact and allowed.
DIARY = {
    "a numbered session": r"\bsessions? \d",
    "a working session": r"\b(this|next|previous|earlier|last|that) session\b",
    "a helper": r"(?<!pose )(?<!autocast )\bhelpers?\b",
    "an engineer": r"\bengineers?\b",
    "an issue number": r"\bissues? #?\d",
    "superseded text": r"\bsuperseded\b",
    "what landed when": r"\blanded (this|in|since|on)\b",
    "development notes": r"LIBRARY-NOTES|\bdevelopment (VM|machine)\b",
}
DIARY_RE = {what: re.compile(p, re.IGNORECASE) for what, p in DIARY.items()}

FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.MULTILINE | re.DOTALL)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.IGNORECASE)
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$", re.MULTILINE)
COMMAND = re.compile(r"python -m (h3o(?:\.\w+)*)")
CONF_PATH = re.compile(r"(?<![\w/.-])conf/[\w./-]+?\.ya?ml\b")


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def prose(text: str) -> str:
    """Markdown without its fenced code blocks and inline code: where links and headings live."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def notebook_text(path: Path) -> str:
    """Every cell's source and every text output of a notebook, as one string."""
    nb = json.loads(path.read_text(encoding="utf-8"))
    parts = []
    for cell in nb["cells"]:
        parts.append("".join(cell.get("source", "")))
        for out in cell.get("outputs", []):
            parts.append("".join(out.get("text", "")))
            for value in out.get("data", {}).values():
                if isinstance(value, (str, list)):
                    parts.append("".join(value))
    return "\n".join(parts)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, title in HEADING.findall(FENCE.sub("", path.read_text(encoding="utf-8"))):
        base = slug(title)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[str]:
    text = prose(path.read_text(encoding="utf-8"))
    return LINK.findall(text) + HTML_SRC.findall(text)


def diary_hits(text: str) -> list[str]:
    hits = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for what, rx in DIARY_RE.items():
            m = rx.search(line)
            if m:
                hits.append(f"line {lineno}: {what}: {m.group(0)!r} in {line.strip()[:120]!r}")
    return hits


def test_diary_patterns_catch_what_they_are_for():
    for phrase in ["Measured in session 4", "sessions 4-5", "issue 11's targets", "see issue #7", "the helper's run",
                   "four other engineers' jobs", "superseded by the section above", "This session found", "landed in the last round"]:
        assert diary_hits(phrase), phrase
    for phrase in ["the ONNX Runtime session is created", "pose helpers", "one autocast helper", "`pending`",
                   "model.aux.depth.target: voxel_entry", "errors: correct / false occupied / missed / wrong class",
                   "the SSC target of the official completion evaluation", "GPU latency: not yet measured",
                   "f0_dense2d | 1/3 (2 pending)", "(target 2×: **missed**)", "| all heads ≤ 1.5× | 1.31× | met |",
                   "to be measured on a GPU", "not supported on Windows"]:
        assert not diary_hits(phrase), phrase


@pytest.mark.parametrize("path", DIARY_FILES, ids=lambda p: rel(p))
def test_no_words_about_how_the_project_is_made(path):
    text = notebook_text(path) if path.suffix == ".ipynb" else path.read_text(encoding="utf-8")
    hits = diary_hits(text)
    assert not hits, f"{rel(path)} speaks of how the project is developed:\n" + "\n".join(hits)


def test_docs_pages_exist():
    """The pages the README points users to, and no development notes beside them."""
    names = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert {"MODEL.md", "DATASETS.md", "FORMAT.md", "EFFICIENCY.md", "SWEEPS.md"} <= names
    assert "REFACTOR-CHECK.md" not in names


# ------------------------------------------------------------------ numbers quoted from results files

NUMBER = r"(-?\d+(?:\.\d+)?)"
QUOTES = {
    # record of a run -> [(README text holding the numbers, one (group) each, the keys of the record they quote)]
    "docs/results/runs/synthetic_demo.json": [
        (r"\| AVX2 only: AMD EPYC, 2 cores [^|\n]*\| 32-true \| 7 epochs, N steps \| [^|\n]* \| N s \| \*\*N\*\* \| N \| N \| N \|",
         ["results.train_steps", "results.train_time_s", "results.miou", "results.per_class_iou.car", "results.fscore", "results.rayiou"]),
        (r"\| default: 7 epochs, N steps \|[^|\n]*\|[^|\n]*\| N s \| \*\*N\*\* \| N \| N \| N \|",
         ["results.train_steps", "results.train_time_s", "results.miou", "results.per_class_iou.car", "results.fscore", "results.rayiou"],
         "docs/DEMO.md"),
        (r"\| H3O, CPU demo [^|\n]*\| \*\*N\*\* \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \| N \|",
         ["results.miou"] + [f"results.per_class_iou.{c}" for c in (
             "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation", "car", "truck",
             "construction_vehicle", "motorcycle", "barrier", "others", "pedestrian", "bicycle", "traffic_cone", "bus")], "docs/DEMO.md"),
        (r"peak memory N GB", ["results.peak_mem_bytes/1e9"], "docs/DEMO.md"),
        (r"fp32, 7 epochs:\nN mIoU, the README's demo", ["results.miou"], "docs/SWEEPS.md"),
        (r"\| trivial baseline: one class per height, fitted on the training labels \| N \|", ["results.baseline.miou"], "docs/DEMO.md"),
        (r"Precision N, recall N", ["results.precision", "results.recall"], "docs/DEMO.md"),
        (r"depth AbsRel N, RMSE N m, δ<1.25 N %; 2D semantic mIoU N; normals\s+N° mean angle, N % within 30°",
         [f"results.reconstruction.{k}" for k in ("depth_abs_rel", "depth_rmse", "depth_delta1", "semantics_miou",
                                                  "normals_mean_angle_deg", "normals_within_30deg")], "docs/DEMO.md"),
    ],
    "docs/results/bench/amd_epyc_demo_step_speedups.json": [
        (r"timed the demo's step with its heads at N s, and N s without the three CPU speed-ups",
         ["train.train_step_s_aux", "train_baseline.train_step_s_aux"], "docs/DEMO.md"),
        (r"\| 3D loss only \| N s \| N s \| N× \|\n\| with the three heads, 1024 rays a sample \| N s \| N s \| N× \|\n\nTwo other",
         ["train_baseline.train_step_s_3d", "train.train_step_s_3d", "train_speedup.3d",
          "train_baseline.train_step_s_aux", "train.train_step_s_aux", "train_speedup.aux"], "docs/EFFICIENCY.md"),
        (r"are N GMAC: N s at the run's fp32 matmul rate \(N GMAC/s\), so the 3D-only step\nruns at N % of that rate",
         ["train.train_macs_conv/1e9", "train.train_step_floor_s", "peak_matmul_macs_per_s/1e9", "train.train_3d_fraction_of_matmul/0.01"],
         "docs/EFFICIENCY.md"),
        (r"With the heads the step is N× faster than the\nsame code with its three speed-ups off, the 3D-only step N×",
         ["train_speedup.aux", "train_speedup.3d"], "docs/EFFICIENCY.md"),
        (r"would take N s, against N s for\nthe baseline's 3D-only step", ["train.train_step_floor_s", "train_baseline.train_step_s_3d"],
         "docs/EFFICIENCY.md"),
    ],
    "docs/results/runs/synthetic_demo_evaluate.json": [
        (r"N correct,\n  N of another occupied class, N false occupied and N missed",
         ["voxel_errors.correct", "voxel_errors.wrong_class", "voxel_errors.false_occupied", "voxel_errors.missed"], "docs/DEMO.md"),
        (r"\| H3O, CPU demo [^|\n]*\| \*\*N\*\* \| N \| N \| N \| N \| N \| N \| N \|", ["miou"] + [f"per_class_iou.{c}" for c in (
            "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation", "car")], "docs/DEMO.md"),
    ],
    # the paper-setting bench on the AMD EPYC (``--json`` of the command docs/EFFICIENCY.md shows)
    "docs/results/bench/amd_epyc_fp32.json": [
        (r"inference in fp32 on the AMD EPYC takes N s and N GB peak memory a sample", ["latency_s", "peak_mem_bytes/1e9"]),
        (r"Cost: N TMACs \(conv \+ matmul\), N G sampling MACs, N M parameters", ["macs_conv/1e12", "macs_sampling/1e9", "params/1e6"],
         "docs/EFFICIENCY.md"),
        (r"--json docs/results/bench/amd_epyc_fp32.json`\n\n\|[^\n]*\n\|[^\n]*\n"
         r"\| PyTorch fp32 \(channels-last, norms folded\) \| N s \| N GB \| N % / N % / N % \| N GMAC/s = N % of the peak \| N GMAC/s \|",
         ["latency_s", "peak_mem_bytes/1e9", "stage_share.backbone/0.01", "stage_share.lifter/0.01", "stage_share.occ_head/0.01",
          "achieved_macs_per_s/1e9", "achieved_fraction_of_matmul/0.01", "peak_matmul_macs_per_s/1e9"], "docs/EFFICIENCY.md"),
    ],
    # the demo-scale training step, against the renderer without its geometry cache, in the same run
    "docs/results/bench/amd_epyc_demo_step.json": [
        (r"\| 3D loss only \| N s \| N s \| N× \|", ["train_baseline.train_step_s_3d", "train.train_step_s_3d", "train_speedup.3d"],
         "docs/EFFICIENCY.md"),
        (r"\| with the three heads, 1024 rays a sample \| N s \| N s \| N× \|",
         ["train_baseline.train_step_s_aux", "train.train_step_s_aux", "train_speedup.aux"], "docs/EFFICIENCY.md"),
        (r"the heads cost N× the 3D-only step", ["train.train_step_ratio_aux_vs_3d"], "docs/EFFICIENCY.md"),
        (r"does not touch, reads N s against N s", ["train_baseline.train_step_s_3d", "train.train_step_s_3d"], "docs/EFFICIENCY.md"),
    ],
    "docs/results/demo_recipe_base-seed0_occupancy_rule.json": [
        (r"reaches precision N at recall N and mIoU N: it overshoots", ["precision", "recall", "miou"], "docs/SWEEPS.md"),
    ],
    "docs/results/bench/amd_epyc_demo_step_stride4.json": [
        (r"\| 3D loss only \| N s \| N s \|\n", ["train_baseline.train_step_s_3d", "train.train_step_s_3d"], "docs/EFFICIENCY.md"),
        (r"\| with the three heads, 1024 rays a sample \| N s \| N s \|\n",
         ["train_baseline.train_step_s_aux", "train.train_step_s_aux"], "docs/EFFICIENCY.md"),
    ],
    "docs/results/bench/amd_epyc_demo_step_rall.json": [
        (r"renders N\nrays for the batch and took N s against N s for the 3D-only step: N×",
         ["train.num_rays", "train.train_step_s_aux", "train.train_step_s_3d", "train.train_step_ratio_aux_vs_3d"], "docs/EFFICIENCY.md"),
    ],
    "docs/results/oracle/placed.json": [(r"LiDAR 2D labels score N mIoU on these 4 scenes", ["miou_mean"], "docs/SWEEPS.md")],
    "docs/results/oracle/placed_nb6.json": [(r"and N with the six neighbouring poses", ["miou_mean"], "docs/SWEEPS.md")],
    "docs/results/oracle/lidar_r1024.json": [(r"through the renderer reaches N \(`lidar_r1024`\)", ["miou_mean"], "docs/SWEEPS.md")],
    "docs/results/oracle/lidar_r1024_nearest.json": [(r"Read voxel by voxel, the fit reaches\n  N with the LiDAR labels", ["miou_mean"],
                                                      "docs/SWEEPS.md")],
    # trained models on the oracle's scenes (python -m h3o.evaluate ... data.limit_val=4 --json FILE)
    "docs/results/oracle/trained/f0_r1024-seed0.json": [(r"score N and [\d.]+ mIoU on these 4 scenes \(seeds 0 and 1", ["miou"], "docs/SWEEPS.md")],
    "docs/results/oracle/trained/f0_r1024-seed1.json": [(r"score [\d.]+ and N mIoU on these 4 scenes \(seeds 0 and 1", ["miou"], "docs/SWEEPS.md")],
    "docs/results/oracle/trained/f0_r1024-seed2.json": [(r"2, which never left the fog, N\)", ["miou"], "docs/SWEEPS.md")],
    "docs/results/oracle/trained/f1_r1024-seed0.json": [(r"about twice the N of the model trained", ["miou"], "docs/SWEEPS.md")],
    "docs/results/bench/amd_epyc_demo_step_nb6.json": [
        (r"The step with K = 6 took N s against N s without the neighbour rays: N× \(N of its N rays",
         ["train.train_step_s_aux", "train_baseline.train_step_s_aux", "1/train_speedup.aux", "train.neighbour_rays", "train.num_rays"],
         "docs/EFFICIENCY.md"),
        (r"its two 3D-only steps, which should\nbe equal, read N and N s", ["train.train_step_s_3d", "train_baseline.train_step_s_3d"],
         "docs/EFFICIENCY.md"),
    ],
}
"""Where README.md (or the page a quote names) quotes a run: its record, kept in the repository (``python -m h3o.publish RUN_DIR`` writes a
run's from its folder, ``python -m h3o.bench ... --json FILE`` a bench's), so the quotes are checked in every clone."""


def value_at(results: dict, key: str) -> float:
    """The number at the dotted ``key`` of ``results``; ``key/D`` divides it by D (e.g. bytes to GB), ``1/key``
    is its reciprocal (a slow-down quoted from a speed-up)."""
    if key.startswith("1/"):
        return 1.0 / value_at(results, key[2:])
    key, _, divisor = key.partition("/")
    for part in key.split("."):
        results = results[part]
    return float(results) / float(divisor or 1)


def quote_mismatches(text: str, results: dict, quotes: list) -> list[str]:
    """The quotes of ``results`` in ``text`` that are missing or differ from the file's value rounded to the
    decimals written ("N" in a pattern is one number)."""
    bad = []
    for pattern, keys in quotes:
        m = re.search(pattern.replace("N", NUMBER), text)
        if m is None:
            bad.append(f"no text matches {pattern!r}")
            continue
        assert len(m.groups()) == len(keys), (pattern, keys)
        for written, key in zip(m.groups(), keys):
            decimals = len(written.partition(".")[2])
            if round(value_at(results, key), decimals) != float(written):
                bad.append(f"{key}: README says {written}, the file {value_at(results, key):.{decimals + 2}f}")
    return bad


def test_the_quote_check_catches_a_wrong_number():
    quotes = [(r"Precision N, recall N", ["precision", "recall"]), (r"mIoU \*\*N\*\*", ["per_class_iou.car"])]
    results = {"precision": 74.04, "recall": 95.66, "per_class_iou": {"car": 25.864}, "peak": 1931231232}
    assert quote_mismatches("Precision 74.0, recall 95.7; mIoU **25.86**", results, quotes) == []
    assert quote_mismatches("Precision 74.1, recall 95.7; mIoU **25.86**", results, quotes) == [
        "precision: README says 74.1, the file 74.040"]
    assert quote_mismatches("Precision 74.0, recall 95.7", results, quotes)[0].startswith("no text matches")
    assert quote_mismatches("peak 1.93 GB", results, [(r"peak N GB", ["peak/1e9"])]) == []
    assert quote_mismatches("peak 1.94 GB", results, [(r"peak N GB", ["peak/1e9"])]) == ["peak/1e9: README says 1.94, the file 1.9312"]
    assert quote_mismatches("slower by 2.00x", {"speedup": 0.5}, [(r"slower by Nx", ["1/speedup"])]) == []


@pytest.mark.parametrize("source", sorted(QUOTES))
def test_readme_numbers_equal_the_results_file_they_quote(source):
    """Each quote (pattern, keys[, page]) of ``source`` holds in its page (README.md unless named)."""
    path = ROOT / source
    assert path.is_file(), f"{source} is missing: python -m h3o.publish <run folder> writes it"
    results = json.loads(path.read_text())
    pages: dict[str, list] = {}
    for quote in QUOTES[source]:
        pages.setdefault(quote[2] if len(quote) > 2 else "README.md", []).append(quote[:2])
    for page, quotes in pages.items():
        text = (ROOT / page).read_text(encoding="utf-8")
        unmatched = [pattern for pattern, _ in quotes if not re.search(pattern.replace("N", NUMBER), text)]
        assert not unmatched, f"{page} no longer holds these quotes of {source} (update QUOTES with the text): {unmatched}"
        bad = quote_mismatches(text, results, quotes)
        assert not bad, f"{page} quotes {source} wrongly:\n" + "\n".join(bad)


def test_readme_test_count_is_the_suites(request):
    """The number of tests README.md says the suite runs is the number collected, checked when the whole
    suite is collected (``make test``)."""
    files = {Path(str(item.fspath)).name for item in request.session.items}
    if files != {p.name for p in (ROOT / "tests").glob("test_*.py")}:
        pytest.skip("only part of the suite is collected")
    m = re.search(r"\bran (\d+) tests in", README.read_text(encoding="utf-8"))
    assert m, "README.md no longer says how many tests the suite runs"
    assert int(m.group(1)) == len(request.session.items), f"README.md says {m.group(1)} tests, the suite has {len(request.session.items)}"


@pytest.mark.parametrize("folder", ["conf/experiments", "conf/sweeps"])
def test_readme_config_table_lists_every_file_of(folder):
    """The README's table of configs names every file of conf/experiments and conf/sweeps, and no other."""
    row = next((ln for ln in README.read_text(encoding="utf-8").splitlines() if ln.startswith(f"| `{folder}/*.yaml` |")), None)
    assert row, f"README.md has no table row for {folder}/*.yaml"
    listed = set(re.findall(r"`([\w.]+)`", row.split("|")[2]))
    assert listed == {p.stem for p in (ROOT / folder).glob("*.yaml")}, f"README.md's {folder} row: {sorted(listed)}"


@pytest.mark.parametrize("page", DOC_PAGES, ids=lambda p: rel(p))
def test_relative_links_and_images_resolve(page):
    found = links(page)
    assert found or page.name not in {"README.md", "MODEL.md", "SWEEPS.md"}, f"no links found in {rel(page)}"
    bad = []
    for target in found:
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        if not dest.exists():
            bad.append(f"{target}: {rel(dest) if dest.is_relative_to(ROOT) else dest} does not exist")
        elif anchor and dest.suffix == ".md" and anchor.lower() not in anchors(dest):
            bad.append(f"{target}: no heading with anchor #{anchor} in {rel(dest)}")
    assert not bad, f"{rel(page)}:\n" + "\n".join(bad)


README_MAX_LINES = 250
README_MAX_FINDING_LINES = 12
GENERATED = re.compile(r"^<!-- ([\w-]+):([\w.-]+) begin -->\n(.*?)^<!-- \1:\2 end -->$", re.MULTILINE | re.DOTALL)
TABLE_RULE = re.compile(r"^\|(\s*:?-+:?\s*\|)+$")


def generated_finding_lines(text: str) -> list[str]:
    """The finding lines of ``text``'s generated blocks (between ``<!-- KIND:NAME begin -->`` and
    ``<!-- KIND:NAME end -->``, what a command wrote): each bullet (a line starting with ``- `` or ``* ``) and each
    table row below a table's rule line (``|---|``); the block's prose, the header row and the rule are not findings."""
    out = []
    for block in GENERATED.finditer(text):
        in_table = False
        for line in block.group(3).splitlines():
            line = line.strip()
            if TABLE_RULE.match(line):
                in_table = True
            elif line.startswith("|") and in_table:
                out.append(line)
            else:
                in_table = False
                if line.startswith(("- ", "* ")):
                    out.append(line)
    return out


def test_generated_finding_lines_known_answer():
    text = ("- typed, not generated\n<!-- findings:x begin -->\nGenerated by ...\n\n- **a**: +1\n* **b**: -1\n<!-- findings:x end -->\n"
            "<!-- headline:y begin -->\n| comparison | mean |\n|---|:---:|\n| a | +1 |\n| b | -1 |\n\nnote\n<!-- headline:y end -->\n"
            "| typed | 2 |\n<!-- sweep:z begin -->\n| v |\n|---|\n| c |\n<!-- sweep:w end -->\n")
    assert generated_finding_lines(text) == ["- **a**: +1", "* **b**: -1", "| a | +1 |", "| b | -1 |"]


def test_readme_is_a_short_front_page():
    """README.md holds at most README_MAX_LINES lines and, in its generated blocks, at most README_MAX_FINDING_LINES
    finding lines (``generated_finding_lines``); every begin marker has its end marker, so no block goes uncounted.
    The full findings live in docs/SWEEPS.md."""
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= README_MAX_LINES, f"README.md has {len(text.splitlines())} lines, at most {README_MAX_LINES} allowed"
    begins = re.findall(r"^<!-- [\w-]+:[\w.-]+ begin -->$", text, re.MULTILINE)
    assert len(begins) == len(GENERATED.findall(text)), "README.md has a generated block without its end marker"
    found = generated_finding_lines(text)
    assert len(found) <= README_MAX_FINDING_LINES, (
        f"README.md shows {len(found)} generated finding lines, at most {README_MAX_FINDING_LINES}:\n" + "\n".join(found))


def test_readme_relative_links_point_into_the_repository():
    """Every relative link and image of README.md names a file or folder of the repository that a clone has:
    inside the repository root, present, and not git-ignored (no run folder, no downloaded data)."""
    targets = sorted({t.partition("#")[0] for t in links(README) if not re.match(r"^[a-z][a-z0-9+.-]*:", t, re.IGNORECASE)} - {""})
    assert targets, "no relative links found in README.md"
    bad = [t for t in targets if not (ROOT / t).resolve().is_relative_to(ROOT) or not (ROOT / t).exists()]
    assert not bad, f"README.md links outside the repository or to nothing: {bad}"
    if (ROOT / ".git").exists():
        ignored = subprocess.run(["git", "check-ignore", "--no-index", *targets], cwd=ROOT, capture_output=True, text=True).stdout.split()
        assert not ignored, f"README.md links to git-ignored paths, which a clone lacks: {ignored}"


def test_slug_follows_github():
    assert slug("Scoring (as the official scripts)") == "scoring-as-the-official-scripts"
    assert slug("GPUs and multi-node") == "gpus-and-multi-node"
    assert slug("Pictures: `h3o.viz` and `python -m h3o.evaluate --viz N`") == "pictures-h3oviz-and-python--m-h3oevaluate---viz-n"


@pytest.mark.parametrize("page", DOC_PAGES, ids=lambda p: rel(p))
def test_named_config_files_exist(page):
    named = sorted(set(CONF_PATH.findall(page.read_text(encoding="utf-8"))))
    missing = [p for p in named if not (ROOT / p).is_file()]
    assert not missing, f"{rel(page)} names config files that do not exist: {missing}"


def test_readme_names_the_shipped_configs():
    named = set(CONF_PATH.findall(README.read_text(encoding="utf-8")))
    assert {"conf/synthetic.yaml", "conf/occ3d_nuscenes.yaml", "conf/semantickitti.yaml"} <= named


HELP_SCRIPT = r"""
import contextlib, io, json, runpy, sys, warnings
names, result = sys.argv[1:], {}
for name in names:
    sys.argv = [name, "--help"]
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            runpy.run_module(name, run_name="__main__", alter_sys=True)
        code = "returned without exiting"
    except SystemExit as e:
        code = 0 if e.code is None else e.code
    except BaseException as e:
        code = f"{type(e).__name__}: {e}"
    result[name] = {"code": code if isinstance(code, (int, str)) else str(code), "usage": "usage:" in out.getvalue()}
print("H3O-HELP " + json.dumps(result))
"""


def test_readme_commands_accept_help():
    """Each distinct ``python -m h3o.X`` of the README, run with ``--help`` in one fresh interpreter (one
    start-up for all), exits 0 after printing an argparse usage line."""
    modules = sorted(set(COMMAND.findall(README.read_text(encoding="utf-8"))))
    assert len(modules) >= 8 and "h3o.fit" in modules, modules
    proc = subprocess.run([sys.executable, "-c", HELP_SCRIPT, *modules], cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("H3O-HELP ")]
    assert proc.returncode == 0 and lines, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    result = json.loads(lines[-1].removeprefix("H3O-HELP "))
    bad = {m: r for m, r in result.items() if r["code"] != 0 or not r["usage"]}
    assert not bad, f"README commands that do not accept --help: {bad}"


CODE_DIARY = {  # in code and configs: "todo" may name a variable, so these are written case by case
    "a numbered session": re.compile(r"\bsessions? \d", re.IGNORECASE),
    "an issue number": re.compile(r"\bissues? #?\d", re.IGNORECASE),
    "development notes": re.compile(r"LIBRARY-NOTES"),
    "unfinished work": re.compile(r"\bTODO\b|\bFIXME\b|\bto be measured\b"),
}
CODE_FILES = sorted([*(ROOT / "h3o").rglob("*.py"), *(ROOT / "conf").rglob("*.yaml"), ROOT / "Makefile", ROOT / ".ci" / "run",
                     *(p for p in (ROOT / "tests").glob("*.py") if p.name != "test_docs.py")])


def test_code_comments_and_configs_do_not_speak_of_how_the_project_is_made():
    assert CODE_DIARY["an issue number"].search("(issue 11: ...)") and not CODE_DIARY["unfinished work"].search("todo = []")
    hits = []
    for path in CODE_FILES:
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for what, rx in CODE_DIARY.items():
                m = rx.search(line)
                if m:
                    hits.append(f"{rel(path)}:{lineno}: {what}: {m.group(0)!r}")
    assert not hits, "\n".join(hits)
