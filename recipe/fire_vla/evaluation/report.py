"""The evaluation report: paper tables + figures from the per-sample records of three methods.

Inputs: the evaluation-split JSONLs of the reference (SFT), the baseline (GRPO) and the method
(FIRE-VLA) written by :mod:`recipe.fire_vla.evaluation.evaluate`, the frozen detector JSON written by
:mod:`recipe.fire_vla.evaluation.calibrate` (loaded unchanged), and the dataset records (front images).
The run's task (its config, :class:`~recipe.fire_vla.evaluation.view.RunView`) gives the metric horizons, the
severe-error threshold, the winsorizing caps and the wording of the coordinates and the reward.
Outputs under ``out_dir``: ``report.md``, ``report.html`` (figures embedded as base64 PNG),
``figures/*.png`` and ``tables.json`` (every table, formatted and raw).

Command: ``python -m recipe.fire_vla stage=report run_dir=RUN`` (RUN/eval/{sft,grpo,fire}/evaluation.jsonl,
RUN/eval/detector.json, the run dataset's records.jsonl -> RUN/report/).
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from fire_plugin.router import FrozenDetector

from ..config import JobConfig
from ..files import atomic_savefig, atomic_write_json, atomic_write_text
from ..tasks import Task
from . import tables as RT
from .calibrate import check_evaluation_against, load_detector
from .curves import curve_figures, training_series
from .mechanism import movement_table, teacher_nll_table, teacher_probe_table
from .qualitative import QualitativeCriteria, bev_figure, select_qualitative
from .records import load_eval_records, sidecar
from .view import RunView

RUN_KEYS = ("sft", "grpo", "fire")
# Settings that must agree across methods (identical sampling for every checkpoint).
SHARED_SETTINGS = (
    "single",
    "group",
    "seed",
    "seed_rule",
    "batch_size",
    "max_pixels",
    "min_pixels",
    "fallback",
    "sample_ids_sha256",
    "prompt_builder",
    "reward",
)


def _settings(path) -> dict | None:
    cfg = sidecar(path, "config")
    return json.loads(cfg.read_text())["settings"] if cfg.exists() else None


def load_report_data(paths: dict, detector, threshold: float, horizons: dict, caps) -> tuple[RT.ReportData, dict]:
    """Load ``{name: jsonl}`` (ordered reference, baseline, method), check that they hold the same
    ordered samples, ground truth and sampling settings; returns ``(data, settings by name)``.
    ``threshold``, ``horizons`` and ``caps`` are the task's (conf/task)."""
    if len(paths) != 3:
        raise ValueError(f"report: expected 3 methods (reference, baseline, method), got {list(paths)}")
    loaded, settings = {}, {}
    for name, path in paths.items():
        if not Path(path).exists():
            raise FileNotFoundError(
                f"report: no eval records for {name!r} at {path} (run python -m recipe.fire_vla stage=eval first)"
            )
        loaded[name] = load_eval_records(path)
        settings[name] = _settings(path)
    first = next(iter(paths))
    ids, scenes, gt, _ = loaded[first]
    for name, (ids_n, scenes_n, gt_n, rec) in loaded.items():
        if ids_n != ids or scenes_n != scenes:
            raise ValueError(f"report: {name!r} does not hold the same ordered samples as {first!r}")
        if not np.array_equal(gt_n, gt):
            raise ValueError(f"report: {name!r} has different ground truth from {first!r}")
        if rec.pred.shape != loaded[first][3].pred.shape:
            raise ValueError(f"report: {name!r} candidates {rec.pred.shape} != {loaded[first][3].pred.shape}")
    known = {n: s for n, s in settings.items() if s is not None}
    for name, s in known.items():
        ref = known[next(iter(known))]
        diff = [k for k in SHARED_SETTINGS if s.get(k) != ref.get(k)]
        if diff:
            raise ValueError(f"report: {name!r} was evaluated with different settings ({', '.join(diff)})")
    det = detector if isinstance(detector, FrozenDetector) else FrozenDetector.load(detector)
    data = RT.ReportData(
        ids, scenes, gt, {n: loaded[n][3] for n in paths}, tuple(paths), det, threshold, dict(horizons), tuple(caps)
    )
    return data, settings


def error_distribution_figure(data: RT.ReportData, out_png, floor: float | None = None) -> None:
    """Candidate Avg. L2 per method: log-binned histogram (log counts) and survival on log-log axes;
    errors below ``floor`` (default: the severe threshold / 1000, 1 cm for driving) are shown at it."""
    floor = data.threshold / 1000.0 if floor is None else floor
    fig = Figure(figsize=(10, 3.8))
    hist_ax, surv_ax = fig.subplots(1, 2)
    values = {n: np.maximum(data.cand_l2(n).ravel(), floor) for n in data.names}
    top = max(float(max(v.max() for v in values.values())), 10 * floor)
    bins = np.logspace(np.log10(floor), np.log10(top * 1.05), 60)
    for name, v in values.items():
        hist_ax.hist(v, bins=bins, histtype="step", lw=1.5, label=name)
        v = np.sort(v)
        surv_ax.step(v, 1.0 - np.arange(v.size) / v.size, where="pre", lw=1.5, label=name)  # P(V >= x)
    for ax in (hist_ax, surv_ax):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axvline(data.threshold, color="grey", ls="--", lw=1)
        ax.set_xlabel(f"candidate Avg. L2 (m, log; values below {floor:g} shown at {floor:g})")
        ax.grid(alpha=0.3, which="both")
    hist_ax.set_ylabel("candidates")
    surv_ax.set_ylabel("P(Avg. L2 >= x)")
    hist_ax.set_title(f"Candidate errors (all S x G={data.group_size})", fontsize=9)
    surv_ax.set_title(f"Tail: survival function (dashed: {data.threshold:g} m)", fontsize=9)
    hist_ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, out_png, dpi=110)


def conventions(data: RT.ReportData, fallback_text: str, n_boot: int, seed: int, task: Task) -> list[str]:
    """The metric conventions, stated for the reader (docs/design.md, "Metric conventions")."""
    g, t = data.group_size, data.threshold
    at = ", ".join(f"L2@{h} (waypoint {k + 1})" for h, k in data.horizons.items())
    return [
        task.frame_text,
        f"Avg. L2 of a trajectory averages that distance over all its waypoints. {at}: the distance at that "
        "waypoint itself (the paper's convention); the columns marked 'cum.' instead average all waypoints up "
        "to that horizon (the ST-P3/VAD convention).",
        task.reward_text,
        "Single-sample: the one n=1 low-temperature response (sampled, so not deterministic). "
        f"G={g}: each per-candidate metric is averaged over the sample's {g} candidates first, then over samples.",
        f"Median and P90/P95/P99 pool all S x {g} candidate Avg. L2 values (numpy's linear interpolation). "
        "CVaR_a is the mean of the candidate values at or above their linear a-quantile. Worst-of-G takes "
        "each sample's largest candidate Avg. L2; the within-sample (intra) std is the population std "
        f"(ddof 0) of the sample's candidates; both are averaged over samples. Any >{t:g}m is the share of "
        f"samples with at least one candidate above {t:g} m. A winsorized mean clips each candidate at the cap "
        "before averaging.",
        "Reward/L2 correlations use one point per sample (mean reward vs. minus mean Avg. L2 over its "
        "candidates); Spearman ranks ties by their average rank.",
        "Persistent: the frozen detector marks a sample when its G reward mean and population std are both "
        "at or below the frozen thresholds and at least the minimum fraction of its candidates is valid. "
        f"Recovery: a sample marked for {data.names[0]} that the same detector no longer marks.",
        f"Paired comparisons ({data.names[2]} minus {data.names[1]}) use a scene-clustered bootstrap: "
        f"{n_boot} replicates (seed {seed}) draw scenes with replacement and keep every sample of a drawn "
        "scene (with multiplicity); both methods are recomputed on the same draw; the interval is the 2.5/97.5 "
        "linear percentile; an interval touching 0 is Inconclusive.",
        "Validity: an answer counts only with one closed <answer> span holding exactly the expected number of "
        f"finite {task.point_text}. Invalid answers are never dropped: they score reward 0 and enter every L2 "
        f"statistic through the fallback trajectory, {fallback_text}. The invalid rate is in tab:validity.",
    ]


def _fallback_text(settings: dict, agent: str = "ego") -> str:
    fb = next((s["fallback"] for s in settings.values() if s), "zeros")
    return f"all-zero waypoints (the {agent} stays put)" if fb == "zeros" else f"the fixed trajectory {fb}"


def _detector_text(d: FrozenDetector, info: dict, source: str) -> str:
    where = source
    if info:
        where += (
            f", calibrated on {info.get('samples')} samples ({info.get('eligible_samples')} with enough "
            f"valid candidates) from {len(info.get('calibration_scenes', []))} scenes"
        )
    return (
        f"Thresholds mean_max = {d.mean_max:.10f}, std_max = {d.std_max:.10f}, min_valid = {d.min_valid:g}, "
        f"loaded unchanged from {where}. The same thresholds apply to every method and are never "
        "recalibrated. "
        + (
            "The evaluation records share no scene with the calibration records (checked)."
            if info.get("calibration_scenes")
            else "Calibration scenes not recorded with the detector: disjointness not checked here."
        )
    )


def _md_table(t: RT.Table) -> str:
    lines = [f"**{t.label}** — {t.title}", "", "| " + " | ".join(t.header) + " |", "|" + "---|" * len(t.header)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in t.rows]
    return "\n".join(lines + [""] + [f"_{n}_" for n in t.notes])


def _html_table(t: RT.Table) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t.header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in t.rows)
    notes = "".join(f"<p class='note'>{html.escape(n)}</p>" for n in t.notes)
    return (
        f"<table><caption><b>{html.escape(t.label)}</b> — {html.escape(t.title)}</caption>"
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>{notes}"
    )


def render(blocks: list) -> tuple[str, str]:
    """Markdown and HTML from blocks ``(kind, ...)``: h, p, ul, table, img (path, caption)."""
    md, page = [], []
    for kind, *args in blocks:
        if kind == "h":
            md.append(f"{'#' * args[1]} {args[0]}")
            page.append(f"<h{args[1]}>{html.escape(args[0])}</h{args[1]}>")
        elif kind == "p":
            md.append(args[0])
            page.append(f"<p>{html.escape(args[0])}</p>")
        elif kind == "ul":
            md.append("\n".join(f"- {item}" for item in args[0]))
            page.append("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in args[0]) + "</ul>")
        elif kind == "table":
            md.append(_md_table(args[0]))
            page.append(_html_table(args[0]))
        elif kind == "img":
            path, caption = Path(args[0]), args[1]
            md.append(f"![{caption}](figures/{path.name})\n\n_{caption}_")
            data = base64.b64encode(path.read_bytes()).decode("ascii")
            page.append(
                f"<figure><img src='data:image/png;base64,{data}' alt='{html.escape(caption)}'>"
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
    style = (
        "body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
        "margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child,"
        "th:first-child{text-align:left}caption{text-align:left;padding:4px}img{max-width:100%}"
        ".note{font-size:90%;color:#555}"
    )
    doc = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>FIRE-VLA evaluation report</title>"
        f"<style>{style}</style></head><body>{''.join(page)}</body></html>\n"
    )
    return "\n\n".join(md) + "\n", doc


def _frozen_detector(detector) -> tuple[FrozenDetector, dict, str]:
    """``(detector, its JSON's info, where it came from)`` for a JSON path or a FrozenDetector."""
    if isinstance(detector, FrozenDetector):
        return detector, {}, "the FrozenDetector passed in"
    if not Path(detector).exists():
        raise FileNotFoundError(
            f"report: no frozen detector at {detector} (run python -m recipe.fire_vla stage=calibrate first)"
        )
    return (*load_detector(detector), str(detector))


def _front_images(view: RunView) -> dict:
    """``{sample_id: image}`` of the run's dataset (``view.dataset()``), or {} without records."""
    from ..data.records import load_records

    data_dir, image_root = view.dataset()
    if not (data_dir / "records.jsonl").exists():
        return {}
    return {
        r.sample_id: r.image for r in load_records(str(data_dir / "records.jsonl"), image_root, schema=view.task.schema)
    }


def _report_tables(data: RT.ReportData, n_boot: int, seed: int, fallback_text: str) -> list:
    """The report's tables in their tables.json order: nominal, stochastic, full, clustered, tail,
    dist, winsor, correlations, recovery, validity."""
    nominal, stochastic, full = RT.nominal_and_stochastic(data)
    clustered, winsor = RT.clustered(data, n_boot, seed)
    tail, dist = RT.robustness(data)
    return [
        nominal,
        stochastic,
        full,
        clustered,
        tail,
        dist,
        winsor,
        RT.correlations(data),
        RT.recovery(data),
        RT.validity(data, fallback_text),
    ]


def _draw_figures(data: RT.ReportData, selections: list, images: dict, figures: Path) -> tuple[Path, Path, bool]:
    """The candidate-error figure and the qualitative BEV panel under ``figures``; returns
    ``(dist_png, bev_png, has_bev)``."""
    dist_png, bev_png = figures / "candidate_errors.png", figures / "qualitative_bev.png"
    error_distribution_figure(data, dist_png)
    has_bev = bev_figure(data, selections, images, bev_png)
    if not has_bev and bev_png.exists():
        bev_png.unlink()  # a stale panel from an earlier run must not pass for this one
    return dist_png, bev_png, has_bev


def _sampling_text(settings: dict) -> str:
    s0 = next((s for s in settings.values() if s), None)
    return (
        "Sampling: single n=1 at temperature {single[temperature]}, G={group[n]} at temperature "
        "{group[temperature]}, top_p {group[top_p]}, at most {group[max_new_tokens]} new tokens, "
        "seed {seed}, batch size {batch_size}; identical for every method.".format(**s0)
        if s0
        else "Sampling settings: no config sidecars found next to the records."
    )


def _intro_blocks(data, names, paths: dict, settings: dict, fallback_text: str, n_boot: int, seed: int, task) -> list:
    """The title, the inputs and sampling, and the metric conventions."""
    return [
        ("h", "FIRE-VLA evaluation report", 1),
        (
            "p",
            f"{data.size} samples from {len(set(data.scenes))} scenes, the same ordered samples for "
            f"every method. Reference: {names[0]}; baseline: {names[1]}; method: {names[2]}. "
            + _sampling_text(settings),
        ),
        ("ul", [f"{n}: {p}" for n, p in paths.items()]),
        ("h", "Metric conventions", 2),
        ("ul", conventions(data, fallback_text, n_boot, seed, task)),
    ]


def _detector_and_validity_blocks(data, det_info: dict, detector_source: str, fallback_text: str, validity) -> list:
    """The frozen detector's thresholds and provenance, then the validity table."""
    return [
        ("h", "Frozen persistent-failure detector", 2),
        ("p", _detector_text(data.detector, det_info, detector_source)),
        ("h", "Validity and fallback", 2),
        ("p", f"Invalid answers are kept and counted; their L2 uses {fallback_text}."),
        ("table", validity),
    ]


def _results_blocks(tables: list, curves: list, probe, mechanism: list, dist_png) -> list:
    """The planning, paired, tail and correlation tables, the training curves, the teacher probe and
    mechanism tables, and the error-distribution figure."""
    nominal, stochastic, full, clustered, tail, dist, winsor, correlations, recovery, _validity = tables
    return [
        ("h", "Planning results", 2),
        ("table", nominal),
        ("table", stochastic),
        ("table", full),
        ("h", "Paired comparisons", 2),
        ("table", clustered),
        ("table", winsor),
        ("h", "Severe tail", 2),
        ("table", tail),
        ("table", dist),
        ("h", "Reward/L2 correlation and recovery", 2),
        ("table", correlations),
        ("table", recovery),
        ("h", "Training curves", 2),
        *(
            [("img", png, caption) for png, caption in curves]
            or [("p", "No training metrics (metrics.jsonl) under the run dir.")]
        ),
        ("h", "Where PSD applies: does the teacher know better?", 2),
        ("table", probe) if probe else ("p", "No FIRE-VLA round saved a teacher probe (teacher_probe.json)."),
        *[("table", t) for t in mechanism],
        ("h", "Figures", 2),
        ("img", dist_png, "Candidate Avg. L2 distributions (log scale)."),
    ]


def _qualitative_blocks(selections: list, criteria: QualitativeCriteria, has_bev: bool, bev_png) -> list:
    """The qualitative panel's selection rule, its selections and, when rendered, the panel."""
    blocks = [
        ("h", "Qualitative panel", 2),
        (
            "p",
            "Categories fixed before rendering, each by a numeric criterion and ranking on the paired "
            f"records; common filter: every candidate of every method valid and at most {criteria.cap:g} m; "
            "distinct scenes; all G candidates shown, no candidate selection. The paper's manual roadway "
            "audit is not automated.",
        ),
        (
            "ul",
            [
                f"({s.key}) {s.title} [{s.criterion}]: "
                + (
                    f"sample {s.sample_id} (scene {s.scene_id}), score {s.score:.4f}, {s.eligible} eligible"
                    if s.index is not None
                    else "no eligible sample (no panel)"
                )
                for s in selections
            ],
        ),
    ]
    if has_bev:
        blocks.append(
            (
                "img",
                bev_png,
                "Input image and top-down view, x forward up, y left (ground truth "
                "black, all G candidates coloured), one shared extent per row.",
            )
        )
    return blocks


def _tables_payload(
    tables: list, probe, mechanism: list, selections: list, data, det_info: dict, paths: dict, n_boot, seed, series
) -> dict:
    """tables.json: every table (formatted and raw), the qualitative selections, the detector, the inputs."""
    d = data.detector
    return {
        "tables": {t.label: t.to_dict() for t in tables + ([probe] if probe else []) + mechanism},
        "qualitative": [s.to_dict() for s in selections],
        "detector": {**d.to_dict(), **{k: v for k, v in det_info.items() if k != "calibration_scenes"}},
        "inputs": {n: str(p) for n, p in paths.items()},
        "n_boot": n_boot,
        "seed": seed,
        "training_curves": series,
    }


def write_report(
    view: RunView,
    *,
    sft=None,
    grpo=None,
    fire=None,
    detector=None,
    out_dir=None,
    criteria: QualitativeCriteria | None = None,
) -> dict:
    """Write report.md, report.html, figures/*.png and tables.json; returns their paths.

    ``view``: the run (its config's ``eval.names``, ``eval.split``, ``eval.n_boot`` and ``eval.seed``,
    its layout, its task: horizons, severe threshold, caps and wording). ``sft``/``grpo``/``fire`` are
    the eval JSONLs of the reference, baseline and method, each by default the layout's
    ``eval/<key>/<split>.jsonl``; ``detector`` (JSON path or a FrozenDetector) the layout's
    ``eval/detector.json``; ``out_dir`` its ``report/``; ``criteria`` the qualitative criteria scaled
    by ``threshold / 10 m``. Front images come from the run's dataset when its records are there.
    """
    cfg, layout, task = view.config, view.layout, view.task
    names, n_boot, seed = tuple(cfg.eval.names), cfg.eval.n_boot, cfg.eval.seed
    given = dict(zip(RUN_KEYS, (sft, grpo, fire)))
    paths = {n: Path(given[k] or layout.eval_records(k, cfg.eval.split)) for n, k in zip(names, RUN_KEYS)}
    out = Path(out_dir or layout.report)
    detector, det_info, detector_source = _frozen_detector(layout.detector if detector is None else detector)
    threshold = task.settings.severe_threshold
    criteria = QualitativeCriteria().scaled(threshold / 10.0) if criteria is None else criteria
    data, settings = load_report_data(paths, detector, threshold, task.horizons, task.settings.winsor_caps)
    check_evaluation_against(det_info, data.scenes)
    images = _front_images(view)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)

    fallback_text = _fallback_text(settings, task.agent)
    tables = _report_tables(data, n_boot, seed, fallback_text)
    selections = select_qualitative(data, criteria)
    dist_png, bev_png, has_bev = _draw_figures(data, selections, images, figures)
    series = training_series(layout.root)
    curves = curve_figures(series, figures)
    probe = teacher_probe_table(layout.root)
    mechanism = [t for t in (teacher_nll_table(layout.root), movement_table(layout.root)) if t]

    blocks = [
        *_intro_blocks(data, names, paths, settings, fallback_text, n_boot, seed, task),
        *_detector_and_validity_blocks(data, det_info, detector_source, fallback_text, tables[-1]),
        *_results_blocks(tables, curves, probe, mechanism, dist_png),
        *_qualitative_blocks(selections, criteria, has_bev, bev_png),
    ]
    md, page = render(blocks)
    result = {
        "markdown": out / "report.md",
        "html": out / "report.html",
        "tables": out / "tables.json",
        "figures": [dist_png] + ([bev_png] if has_bev else []) + [png for png, _ in curves],
    }
    atomic_write_text(result["markdown"], md)
    atomic_write_text(result["html"], page)
    atomic_write_json(
        result["tables"],
        _tables_payload(tables, probe, mechanism, selections, data, det_info, paths, n_boot, seed, series),
    )
    return result


def run_report(cfg: JobConfig) -> dict:
    """``stage=report``: the report of the run's three methods on ``eval.split`` (records from
    RUN/eval/{sft,grpo,fire}, labelled ``eval.names``), with the run's task and dataset images;
    ``cfg`` comes from :func:`saved_config.stage_config`."""
    result = write_report(RunView.of(cfg))
    print(json.dumps({k: str(v) for k, v in result.items()}, indent=1))
    return result
