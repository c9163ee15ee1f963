"""Driving data: record schema, synthetic scenes, nuScenes raw-table loader, splits, prompts.

Modules: ``records`` (DrivingSample, JSONL I/O + validation), ``synthetic`` (the embedded default
dataset + CLI), ``render`` (its front-view images), ``baselines`` (history-only vs image planners
that show the images matter), ``nuscenes`` (raw-table loader + CLI), ``splits`` (paper splits and
the round schedule), ``prompts`` (student / teacher messages, SFT targets). The generator and the
loader are not imported here so that ``python -m recipe.fire_vla.data.synthetic`` runs cleanly.
"""

from .prompts import prompt_text, sft_target, student_context, teacher_context, text_corpus
from .records import DRIVING_SCHEMA, DrivingSample, RecordError, RecordSchema, Sample, load_records, write_records
from .splits import SplitError, SplitManifest, check_splits, make_splits, round_prompts

__all__ = [
    "DRIVING_SCHEMA",
    "DrivingSample",
    "RecordError",
    "RecordSchema",
    "Sample",
    "load_records",
    "write_records",
    "SplitError",
    "SplitManifest",
    "check_splits",
    "make_splits",
    "round_prompts",
    "prompt_text",
    "sft_target",
    "student_context",
    "teacher_context",
    "text_corpus",
]
