"""The failures a job reports as one line (``__main__``), defined apart from the code that raises
them: importing checkpoint.py or the worker group loads torch and transformers (~4 s), which the
read stages (calibrate, report) and the controllers do not otherwise need."""

from __future__ import annotations


class CheckpointWriteError(OSError):
    """A checkpoint could not be written; its staging directory is gone, older checkpoints are intact."""


class NonFiniteError(ArithmeticError):
    """A training step met a non-finite loss term or gradient and stopped before applying it: no
    weight changed and nothing was saved from it (the last checkpoint holds the run so far)."""


class WorkerTimeoutError(RuntimeError):
    """A worker did not answer within ``trainer.worker_timeout_s``."""
