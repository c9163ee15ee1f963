"""The report's sections as blocks for :func:`.report.render`: the introduction and the metric
conventions stated for the reader, the frozen detector and validity, the results tables and
figures, and the qualitative panel's selection rule (the data and the figures: :mod:`.report`).
"""

from __future__ import annotations

from fire_plugin.router import FrozenDetector

from ..tasks import Task
from . import tables as RT
from .qualitative import QualitativeCriteria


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


def fallback_text_of(settings: dict, agent: str = "ego") -> str:
    fb = next((s["fallback"] for s in settings.values() if s), "zeros")
    return f"all-zero waypoints (the {agent} stays put)" if fb == "zeros" else f"the fixed trajectory {fb}"


def detector_text(d: FrozenDetector, info: dict, source: str) -> str:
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


def sampling_text(settings: dict) -> str:
    s0 = next((s for s in settings.values() if s), None)
    return (
        "Sampling: single n=1 at temperature {single[temperature]}, G={group[n]} at temperature "
        "{group[temperature]}, top_p {group[top_p]}, at most {group[max_new_tokens]} new tokens, "
        "seed {seed}, batch size {batch_size}; identical for every method.".format(**s0)
        if s0
        else "Sampling settings: no config sidecars found next to the records."
    )


def intro_blocks(data, names, paths: dict, settings: dict, fallback_text: str, n_boot: int, seed: int, task) -> list:
    """The title, the inputs and sampling, and the metric conventions."""
    return [
        ("h", "FIRE-VLA evaluation report", 1),
        (
            "p",
            f"{data.size} samples from {len(set(data.scenes))} scenes, the same ordered samples for "
            f"every method. Reference: {names[0]}; baseline: {names[1]}; method: {names[2]}. "
            + sampling_text(settings),
        ),
        ("ul", [f"{n}: {p}" for n, p in paths.items()]),
        ("h", "Metric conventions", 2),
        ("ul", conventions(data, fallback_text, n_boot, seed, task)),
    ]


def detector_and_validity_blocks(data, det_info: dict, detector_source: str, fallback_text: str, validity) -> list:
    """The frozen detector's thresholds and provenance, then the validity table."""
    return [
        ("h", "Frozen persistent-failure detector", 2),
        ("p", detector_text(data.detector, det_info, detector_source)),
        ("h", "Validity and fallback", 2),
        ("p", f"Invalid answers are kept and counted; their L2 uses {fallback_text}."),
        ("table", validity),
    ]


#: The caption of fig:mechanism (evaluation/mechanism_figure.py).
MECHANISM_CAPTION = (
    "fig:mechanism. Routed prompts of each FIRE-VLA round: the front image, then top-down (x forward up, "
    "y left drawn left) the truth (black), the student's G answers when the prompt was routed (blue) and "
    "the frozen teacher's greedy answer from its privileged context c^T (red), each with its reward."
)


def results_blocks(tables: list, curves: list, probe, mechanism: list, dist_png, mechanism_png=None) -> list:
    """The planning, paired, tail and correlation tables, the training curves, the teacher probe and
    mechanism tables with the mechanism's picture, and the error-distribution figure."""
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
        *([("img", mechanism_png, MECHANISM_CAPTION)] if mechanism_png else []),
        ("h", "Figures", 2),
        ("img", dist_png, "Candidate Avg. L2 distributions (log scale)."),
    ]


def qualitative_blocks(selections: list, criteria: QualitativeCriteria, has_bev: bool, bev_png) -> list:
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
