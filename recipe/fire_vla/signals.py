"""Clean stops: Ctrl-C and SIGTERM end a job the same way, and controllers pass them on.

A job (``python -m recipe.fire_vla``) turns the first SIGINT or SIGTERM into :class:`Stopped` in
its main thread, so the trainer's ``finally`` shuts the workers and Ray down and nothing is left
half-written (checkpoints and files are atomic); a second signal during that clean-up is ignored,
not allowed to cut it short. Without this, SIGTERM let Ray's C++ handler abort the driver (exit
134, a stack dump, Ray's agents left running). The controllers (``rounds``, ``demo``) run each stage
with :func:`run_child`: a signal they get goes on to the stage, which gets time to stop cleanly.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from collections.abc import Iterator

#: Seconds a stage gets to stop after a signal before it is killed (a job's clean-up: Ray shutdown).
STOP_GRACE_S = 120


class Stopped(KeyboardInterrupt):
    """The job was asked to stop by signal ``signum`` (SIGINT: Ctrl-C, or SIGTERM)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


_STATE = {"stopping": False, "deferring": 0, "pending": None}


def _handler(signum, frame):
    if _STATE["stopping"]:
        print(f"{signal.Signals(signum).name} again: still stopping cleanly, please wait", file=sys.stderr, flush=True)
    elif _STATE["deferring"]:
        _STATE["pending"] = _STATE["pending"] or signum
    else:
        _STATE["stopping"] = True
        raise Stopped(signum)


def install_stop_handlers() -> None:
    """SIGINT and SIGTERM raise :class:`Stopped` once, in the main thread; later ones are ignored.
    Called at the entry and again after Ray starts (its core worker installs its own handler)."""
    import threading

    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, _handler)


@contextlib.contextmanager
def deferred_stop() -> Iterator[None]:
    """Clean-up that a stop must not cut short (shutting workers and Ray down): a signal arriving
    inside is held and raised as :class:`Stopped` when the block ends."""
    _STATE["deferring"] += 1
    try:
        yield
    finally:
        _STATE["deferring"] -= 1
        pending, _STATE["pending"] = _STATE["pending"], None
        if pending and not _STATE["deferring"] and not _STATE["stopping"]:
            _STATE["stopping"] = True
            raise Stopped(pending)


def run_child(cmd: list[str]) -> int:
    """Run one stage as a child process and return its exit status. A :class:`Stopped` (or Ctrl-C)
    received meanwhile is sent on to the child (a terminal's Ctrl-C reaches it too; the child ignores
    the repeat), which gets :data:`STOP_GRACE_S` to stop before it is killed; then it propagates."""
    child = subprocess.Popen(cmd)
    try:
        return child.wait()
    except KeyboardInterrupt as err:
        signum = getattr(err, "signum", signal.SIGINT)
        if child.poll() is None:
            child.send_signal(signum)
        try:
            child.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        raise


def controller_main(run, argv: list[str] | None = None):
    """The command line of a controller that runs stages as children (demo, rounds, study): the stop
    handlers, then ``run(overrides)``; a Ctrl-C or SIGTERM, passed on to the running stage and waited
    for (:func:`run_child`), ends the command with the stage's exit status (130 or 143)."""
    install_stop_handlers()
    try:
        return run(list(sys.argv[1:] if argv is None else argv))
    except KeyboardInterrupt as err:
        raise SystemExit(getattr(err, "exit_code", 130)) from None
