"""A sweep's findings in the docs: the paired, seed-by-seed comparisons its file names (``findings:``,
``h3o.sweeps.plan.Finding``), computed from its published run records (``docs/results/<sweep>/*.json``,
``h3o.sweeps.records``) and written by ``python -m h3o.sweep FILE --publish`` between the markers
``<!-- findings:<name> begin -->`` and ``<!-- findings:<name> end -->`` of docs/SWEEPS.md. README.md shows a
few of them (``HEADLINES``) as one short table between ``<!-- headline:<name> begin -->`` and its end marker,
written by the same command. A target's verdict is the generator's too, so no difference, share or "met" in
such a block is typed by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

from h3o.core.doc_blocks import rewrite_blocks
from h3o.sweeps.plan import FINDING_METRICS, Finding, Sweep
from h3o.sweeps.records import records_dir
from h3o.sweeps.stats import mean_std

KIND = "findings"
HEADLINE_KIND = "headline"
HEADLINES = {
    "label_efficiency": [("f0.05_lidar2d", "f0.05_3d_only", "miou"), ("f0.2_lidar2d", "f0.2_3d_only", "miou"),
                         ("f1_lidar2d", "f1_3d_only", "miou"), ("f1_lidar2d", "f1_3d_only", "rayiou")],
    "neighbour_views": [("f0_sem_depth", "f0_sem_depth_trilinear", "miou"), ("f0_sem_depth_nb6", "f0_sem_depth", "miou"),
                        ("f0_sem_depth_nb6_vox", "f1_nb0", "miou")],
    "demo_recipe": [("stride4", "base", "miou"), ("stride4_lr4e-3", "stride4", "miou"),
                    ("stride4_lr4e-3_cw0.75", "stride4_lr4e-3", "iou_car")],
}
"""The findings README.md shows of a sweep, each named by its two variants and its metric (a, b, metric);
docs/SWEEPS.md shows every finding of the file."""


def read_scores(folder: Path) -> dict[tuple[str, int], dict]:
    """(variant, seed) -> results of every run record in ``folder`` (none when it does not exist).
    Raises ValueError naming a record that does not parse."""
    out = {}
    for path in sorted(Path(folder).glob("*.json")):
        try:
            rec = json.loads(path.read_text())
            out[(str(rec["variant"]), int(rec["seed"]))] = rec["results"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: not a sweep run record ({type(e).__name__}: {e})") from e
    return out


def metric_value(results: dict, metric: str):
    """The number ``metric`` names in one run's results: a top-level key (``miou``, ``rayiou``, ...), or
    ``iou_<class>``: that class's IoU (``per_class_iou``). None where the run has none.

    Raises ValueError for ``iou_<class>`` of a run whose per-class IoUs do not name that class (a typo would
    otherwise leave the comparison empty)."""
    if metric.startswith("iou_"):
        per_class = results.get("per_class_iou")
        if not isinstance(per_class, dict):
            return None
        if metric[4:] not in per_class:
            raise ValueError(f"metric {metric!r}: no class {metric[4:]!r} in the run's per_class_iou {sorted(per_class)}")
        return per_class[metric[4:]]
    return results.get(metric)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def shared_mious(a: dict, b: dict) -> tuple[float | None, float | None]:
    """Each run's mean IoU over the classes that both runs' ``per_class_iou`` hold as finite numbers
    (``miou_shared``); (None, None) when a run has no per-class IoUs or they share no class."""
    pa, pb = a.get("per_class_iou"), b.get("per_class_iou")
    if not isinstance(pa, dict) or not isinstance(pb, dict):
        return None, None
    shared = [c for c in pa if c in pb and _finite(pa[c]) and _finite(pb[c])]
    if not shared:
        return None, None
    return sum(pa[c] for c in shared) / len(shared), sum(pb[c] for c in shared) / len(shared)


def paired_values(f: Finding, scores: dict[tuple[str, int], dict], seeds: list[int]) -> list[tuple[int, float]]:
    """(seed, value) for each of ``seeds`` where both of ``f``'s variants have a finite ``f.metric``
    (``metric_value``; ``miou_shared``: ``shared_mious``): ``a - b`` (gain) or ``100 a / b`` (share; a seed where
    ``b`` is 0 is left out)."""
    out = []
    for seed in seeds:
        ra, rb = scores.get((f.a, seed), {}), scores.get((f.b, seed), {})
        a, b = shared_mious(ra, rb) if f.metric == "miou_shared" else (metric_value(r, f.metric) for r in (ra, rb))
        if not (_finite(a) and _finite(b)):
            continue
        if f.kind == "gain":
            out.append((seed, float(a) - float(b)))
        elif b:
            out.append((seed, 100.0 * float(a) / float(b)))
    return out


def code_difference(a: dict, b: dict) -> tuple[str, str] | None:
    """The two codes that trained the runs whose results are ``a`` and ``b``, when the results show they differ;
    else None. Where both name their ``training_code`` (``h3o.train.folder.training_code``) those are compared,
    else their ``code_version`` (the whole package's sources, which hold the training code, so equal versions
    mean equal training code). A run whose results name neither (trained before they were stored) shows no
    code, and is compared with nothing."""
    for key in ("training_code", "code_version"):
        if a.get(key) and b.get(key):
            x, y = str(a[key]), str(b[key])
            return None if x == y else (x, y)
    return None


def code_differences(f: Finding, scores: dict[tuple[str, int], dict], seeds: list[int]) -> dict[tuple[str, str], list[int]]:
    """(a's code, b's code) -> the seeds, among ``paired_values``', where ``f``'s two runs were trained by
    different code (``code_difference``); empty when every pair shares its training code."""
    out: dict[tuple[str, str], list[int]] = {}
    for seed, _ in paired_values(f, scores, seeds):
        diff = code_difference(scores[(f.a, seed)], scores[(f.b, seed)])
        if diff is not None:
            out.setdefault(diff, []).append(seed)
    return out


def _code_note(differences: dict[tuple[str, str], list[int]]) -> str:
    return "; ".join(f"**trained by different code: `{x}` vs `{y}`** (seed{'s' if len(seeds) > 1 else ''} "
                     f"{', '.join(map(str, seeds))})" for (x, y), seeds in differences.items())


def _title(metric: str) -> str:
    return FINDING_METRICS.get(metric, f"{metric[4:]} IoU" if metric.startswith("iou_") else metric)


def _fmt(kind: str, v: float) -> str:
    return f"{v:+.2f}" if kind == "gain" else f"{v:.0f} %"


def _mean_text(kind: str, m: float, s: float, n: int) -> str:
    """A gain's mean ± std in points (``+1.25 ± 0.22``), a share's in percent (``46 ± 2 %``); no std for one seed."""
    if kind == "gain":
        return f"{m:+.2f}" + ("" if n < 2 else f" ± {s:.2f}")
    return f"{m:.0f}" + ("" if n < 2 else f" ± {s:.0f}") + " %"


def finding_line(f: Finding, values: list[tuple[int, float]], seeds_total: int,
                 differences: dict[tuple[str, str], list[int]] | None = None) -> str:
    """One markdown bullet: the mean ± std over the paired seeds, each seed's value, the target's verdict, and
    the seeds whose two runs were trained by different code (``differences``, ``code_differences``)."""
    head = f"- **{f.label}** (`{f.a}` {'−' if f.kind == 'gain' else '/'} `{f.b}`, {_title(f.metric)})"
    if not values:
        return head + f": no seed has both runs yet (0 of {seeds_total})" + (f"; target {_target(f)}: not measured." if f.target is not None else ".")
    m, s, n = mean_std(v for _, v in values)
    value = _mean_text(f.kind, m, s, n) + (" points" if f.kind == "gain" else "")
    per_seed = ", ".join(f"seed {seed} {_fmt(f.kind, v)}" for seed, v in values)
    line = f"{head}: {value}, {n} of {seeds_total} seeds ({per_seed})"
    if f.target is not None:
        line += f"; target {_target(f)}: {'met' if m >= f.target else 'missed'}"
    if differences:
        line += "; " + _code_note(differences)
    return line + "."


def _target(f: Finding) -> str:
    return f"≥ {f.target:+.2f}" if f.kind == "gain" else f"≥ {f.target:.0f} %"


def findings_block(sweep: Sweep, scores: dict[tuple[str, int], dict], source: str) -> str:
    """The markdown block of ``sweep``'s findings from ``scores`` (``read_scores``); ``source`` names the records' folder."""
    lines = [f"Generated by `python -m h3o.sweep ... --publish` from the run records in [{source}]({source}); each "
             "comparison pairs the two variants seed by seed (the same seed: the same kept scenes and initial weights) "
             "and gives the mean ± sample std over the seeds where both finished, each seed's value, and the target's "
             "verdict on the mean; seeds whose two runs were trained by different code (`h3o.train.folder.training_code`, "
             "else `code_version`) are marked with both codes.", ""]
    lines += [finding_line(f, paired_values(f, scores, sweep.seeds), len(sweep.seeds), code_differences(f, scores, sweep.seeds))
              for f in sweep.findings]
    return "\n".join(lines)


def headline_findings(sweep: Sweep) -> list[Finding]:
    """The findings of ``sweep`` that ``HEADLINES`` names, in that order (none for a sweep it does not name).
    Raises ValueError where a name matches no finding of the file, or more than one."""
    out = []
    for a, b, metric in HEADLINES.get(sweep.name, []):
        found = [f for f in sweep.findings if (f.a, f.b, f.metric) == (a, b, metric)]
        if len(found) != 1:
            raise ValueError(f"sweep {sweep.name}: HEADLINES names ({a}, {b}, {metric}), which matches {len(found)} of its findings")
        out += found
    return out


def headline_row(f: Finding, values: list[tuple[int, float]], seeds_total: int,
                 differences: dict[tuple[str, str], list[int]] | None = None) -> str:
    """One table row: the finding, its mean ± std over the paired seeds, how many seeds, the target's verdict;
    the comparison names the seeds whose two runs were trained by different code (``code_differences``)."""
    what = f"{f.label} (`{f.a}` {'−' if f.kind == 'gain' else '/'} `{f.b}`, {_title(f.metric)})"
    if differences:
        what += "; " + _code_note(differences)
    if not values:
        return f"| {what} | - | 0 of {seeds_total} | " + (f"{_target(f)}: not measured |" if f.target is not None else "- |")
    m, s, n = mean_std(v for _, v in values)
    value = _mean_text(f.kind, m, s, n)
    verdict = f"{_target(f)}: {'met' if m >= f.target else 'missed'}" if f.target is not None else "-"
    return f"| {what} | {value} | {n} of {seeds_total} | {verdict} |"


def headline_block(sweep: Sweep, picked: list[Finding], scores: dict[tuple[str, int], dict], source: str) -> str:
    """README.md's table of ``picked`` (``headline_findings``) from ``scores``; ``source`` names the records' folder."""
    lines = [f"Generated by `python -m h3o.sweep conf/sweeps/{sweep.name}.yaml --publish` from the run records in "
             f"[{source}]({source}): mean ± sample std over the seeds where both runs finished, in points (a share: "
             "percent of the second run's score).", "",
             "| comparison | mean ± std | seeds | target |", "|---|---|---|---|"]
    lines += [headline_row(f, paired_values(f, scores, sweep.seeds), len(sweep.seeds), code_differences(f, scores, sweep.seeds))
              for f in picked]
    return "\n".join(lines)


def publish_findings(sweep: Sweep, repo: Path, targets=("docs/SWEEPS.md",)) -> list[Path]:
    """Rewrite ``sweep``'s findings blocks in ``targets`` (files under ``repo``) and its headline block in
    README.md from its records there; returns the files rewritten (none when the sweep names no findings)."""
    if not sweep.findings:
        return []
    folder = records_dir(repo, sweep.name)
    scores = read_scores(folder)
    written, _ = rewrite_blocks(repo, targets, sweep.name, KIND, folder.relative_to(repo),
                                lambda link: findings_block(sweep, scores, link))
    picked = headline_findings(sweep)
    if picked:
        front, _ = rewrite_blocks(repo, ("README.md",), sweep.name, HEADLINE_KIND, folder.relative_to(repo),
                                  lambda link: headline_block(sweep, picked, scores, link))
        written += front
    return written
