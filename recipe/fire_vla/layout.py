"""Where a run keeps what it writes: :class:`RunLayout`, plain paths (no project import: the config,
the stages and the read stages' ``evaluation.view.RunView`` all build on it).

Everything a run writes lives under ``run_dir``::

    data/                 dataset (records.jsonl, images/) + splits.json  (synthetic: generated)
    base_model/           tiny random Qwen2.5-VL (model.name=tiny) built offline
    sft/model/            the common initial checkpoint (merged HF dir)
    grpo/                 the GRPO baseline job (checkpoints/, model/, metrics.jsonl, done.json)
    fire/round1/, ...     FIRE-VLA rounds; round k starts from fire/round{k-1}/model; fire/rounds.json
    eval/<name>/<split>.jsonl, eval/detector.json    evaluation records, the frozen detector
    report/               the report
"""

from __future__ import annotations

from pathlib import Path


class RunLayout:
    def __init__(self, run_dir: str | Path):
        self.root = Path(run_dir)

    data = property(lambda self: self.root / "data")
    base_model = property(lambda self: self.root / "base_model")
    sft = property(lambda self: self.root / "sft")
    grpo = property(lambda self: self.root / "grpo")
    eval = property(lambda self: self.root / "eval")
    report = property(lambda self: self.root / "report")
    detector = property(lambda self: self.eval / "detector.json")
    rounds_file = property(lambda self: self.root / "fire" / "rounds.json")
    #: the jobs whose config.json tells the run's settings, first found wins (a run started from
    #: init_checkpoint has no SFT stage)
    config_jobs = property(lambda self: (self.sft, self.grpo, self.fire_round(1)))

    def fire_round(self, k: int) -> Path:
        return self.root / "fire" / f"round{k}"

    def merged(self, job_dir: Path) -> Path:
        return job_dir / "model"

    def job(self, cfg) -> Path:
        """The directory the job of ``cfg`` (a JobConfig) writes: sft/, grpo/ or fire/round{k}/."""
        if cfg.stage == "sft":
            return self.sft
        return self.grpo if cfg.algorithm.name == "grpo" else self.fire_round(cfg.round or 1)

    def eval_records(self, name: str, split: str) -> Path:
        return self.eval / name / f"{split}.jsonl"

    def method_model(self, name: str, rounds: int) -> Path:
        """The checkpoint a method name refers to (``sft``, ``grpo``; ``fire``: the last of the
        ``rounds`` configured rounds, whether or not it is there: ``evaluate.method_checkpoint``)."""
        return self.merged(self.fire_round(rounds) if name == "fire" else self.root / name)

    def dataset(self, data) -> tuple[Path, str]:
        """``(dataset dir, image root)`` of a ``data`` config section: ``data.root`` / ``data.image_root`` (a nuScenes run keeps its
        records outside the run dir and its images under the dataroot; a relative ``data.root`` is
        relative to the working directory, as in training), else ``data/`` with images relative to it."""
        root = Path(data.root) if data.root else self.data
        return root, str(data.image_root or root)
