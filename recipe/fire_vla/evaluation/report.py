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
from ..files import atomic_dir, atomic_savefig, atomic_write_json, atomic_write_text
from . import report_sections as S
from . import tables as RT
from .calibrate import check_evaluation_against, load_detector
from .curves import curve_figures, training_series
from .mechanism import movement_table, teacher_nll_table, teacher_probe_table
from .mechanism_figure import mechanism_examples, mechanism_figure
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


def _dataset_records(view: RunView) -> dict:
    """``{sample_id: sample}`` of the run's dataset (``view.dataset()``), or {} without records."""
    from ..data.records import load_records

    data_dir, image_root = view.dataset()
    if not (data_dir / "records.jsonl").exists():
        return {}
    return {r.sample_id: r for r in load_records(str(data_dir / "records.jsonl"), image_root, schema=view.task.schema)}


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
    records = _dataset_records(view)
    images = {k: r.image for k, r in records.items()}
    fallback_text = S.fallback_text_of(settings, task.agent)
    tables = _report_tables(data, n_boot, seed, fallback_text)
    selections = select_qualitative(data, criteria)
    series = training_series(layout.root)
    probe = teacher_probe_table(layout.root)
    mechanism = [t for t in (teacher_nll_table(layout.root), movement_table(layout.root)) if t]
    # One set: every file is written into a staging dir that replaces the report dir whole, so a
    # stopped report leaves the previous set (or none), never a new report.md beside older tables.
    with atomic_dir(out) as staging:
        figures = staging / "figures"
        figures.mkdir()
        dist_png, bev_png, has_bev = _draw_figures(data, selections, images, figures)
        curves = curve_figures(series, figures)
        mechanism_png = figures / "mechanism.png"
        if not mechanism_figure(mechanism_examples(layout.root), records, mechanism_png, task.num_points, task.dim):
            mechanism_png = None
        blocks = [
            *S.intro_blocks(data, names, paths, settings, fallback_text, n_boot, seed, task),
            *S.detector_and_validity_blocks(data, det_info, detector_source, fallback_text, tables[-1]),
            *S.results_blocks(tables, curves, probe, mechanism, dist_png, mechanism_png),
            *S.qualitative_blocks(selections, criteria, has_bev, bev_png),
        ]
        md, page = render(blocks)
        atomic_write_text(staging / "report.md", md)
        atomic_write_text(staging / "report.html", page)
        payload = _tables_payload(tables, probe, mechanism, selections, data, det_info, paths, n_boot, seed, series)
        atomic_write_json(staging / "tables.json", payload)
    drawn = (
        [dist_png] + ([bev_png] if has_bev else []) + [png for png, _ in curves] + [mechanism_png] * bool(mechanism_png)
    )
    return {
        "markdown": out / "report.md",
        "html": out / "report.html",
        "tables": out / "tables.json",
        "figures": [out / "figures" / png.name for png in drawn],
    }


def run_report(cfg: JobConfig) -> dict:
    """``stage=report``: the report of the run's three methods on ``eval.split`` (records from
    RUN/eval/{sft,grpo,fire}, labelled ``eval.names``), with the run's task and dataset images;
    ``cfg`` comes from :func:`saved_config.stage_config`."""
    result = write_report(RunView.of(cfg))
    print(json.dumps({k: str(v) for k, v in result.items()}, indent=1))
    return result
