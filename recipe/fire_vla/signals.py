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
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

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


def _stop(children: Sequence[subprocess.Popen], signum: int) -> None:
    """Send ``signum`` on to the children still running, give them :data:`STOP_GRACE_S` together,
    then kill what is left."""
    for child in children:
        if child.poll() is None:
            child.send_signal(signum)
    deadline = time.monotonic() + STOP_GRACE_S
    for child in children:
        try:
            child.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def _stop_with_parent(parent: int):
    """A ``preexec_fn``: the stage gets SIGTERM (a clean stop) when the controller that started it
    dies, however it dies: a SIGKILLed controller leaves no stage running on (Linux's
    ``PR_SET_PDEATHSIG``; elsewhere nothing). A controller that died before the call is caught by
    the parent pid having changed."""

    def arm() -> None:
        if not sys.platform.startswith("linux"):
            return
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGTERM)

    return arm


def _popen(cmd: list[str], **kwargs) -> subprocess.Popen:
    return subprocess.Popen(cmd, preexec_fn=_stop_with_parent(os.getpid()), **kwargs)


def run_child(cmd: list[str]) -> int:
    """Run one stage as a child process and return its exit status. A :class:`Stopped` (or Ctrl-C)
    received meanwhile is sent on to the child (a terminal's Ctrl-C reaches it too; the child ignores
    the repeat), which gets :data:`STOP_GRACE_S` to stop before it is killed; then it propagates."""
    child = _popen(cmd)
    try:
        return child.wait()
    except KeyboardInterrupt as err:
        _stop([child], getattr(err, "signum", signal.SIGINT))
        raise


@dataclass(frozen=True)
class Child:
    """One stage for :func:`run_children`: its title, command line, the file its output goes to (None:
    this terminal), and the title of the stage it needs finished first (None: it can start at once)."""

    title: str
    cmd: list[str]
    log: Path | None = None
    after: str | None = None


def _start(child: Child, env: dict) -> subprocess.Popen:
    if child.log is None:
        print(f"\n=== {child.title}: python {' '.join(child.cmd[1:])}", flush=True)
        return _popen(child.cmd, env=env)
    child.log.parent.mkdir(parents=True, exist_ok=True)
    print(f"=== {child.title}: started, output in {child.log}", flush=True)
    with open(child.log, "w") as out:  # the child holds its own copy of the handle
        return _popen(child.cmd, stdout=out, stderr=subprocess.STDOUT, env=env)


def run_children(children: Sequence[Child], width: int, threads: int | None = None) -> dict[str, int]:
    """Run independent stages side by side: at most ``width`` at once, in list order, each once the
    stage it comes ``after`` exited 0 (one not in ``children`` counts as done); returns the exit
    status of every stage that ran, by title.

    Each child gets ``threads`` torch threads (``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``; None: as
    this process has them), so that the stages share the cores instead of each taking them all,
    and writes its output to its own ``log`` (interleaved progress bars would be unreadable; one
    stage at a time may write here). A stage whose prerequisite failed is not started; the others
    still run to the end, so a re-run skips what they finished. A stop is sent on to every running
    child, as :func:`run_child` does."""
    env = dict(os.environ)
    if threads is not None:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    titles = {c.title for c in children}
    waiting, running, status = list(children), {}, {}
    try:
        while True:
            for child in [c for c in waiting if c.after not in titles or c.after in status]:
                if child.after in status and status[child.after] != 0:
                    waiting.remove(child)  # its input is missing: not run
                elif len(running) < width:
                    waiting.remove(child)
                    running[child.title] = (_start(child, env), time.perf_counter())
            if not running:  # all done (or only stages that wait on one that never ran)
                return status
            time.sleep(0.1)  # a poll, not os.wait(): that would reap children behind Popen's back
            for title, (proc, start) in list(running.items()):
                if proc.poll() is not None:
                    del running[title]
                    status[title] = proc.returncode
                    how = "done" if proc.returncode == 0 else f"exited with status {proc.returncode}"
                    print(f"=== {title}: {how} in {time.perf_counter() - start:.0f} s", flush=True)
    except KeyboardInterrupt as err:
        _stop([proc for proc, _ in running.values()], getattr(err, "signum", signal.SIGINT))
        raise


def controller_main(run, argv: list[str] | None = None, usage: str = ""):
    """The command line of a controller that runs stages as children (demo, rounds, study): ``--help``
    prints ``usage`` (the controller's docstring) and exits 0; then the stop handlers and
    ``run(overrides)``. An override Hydra cannot parse, an unknown key or a value of the wrong type
    is one line (``config error: ...``, exit 1) before any stage starts. A Ctrl-C or SIGTERM, passed
    on to the running stage and waited for (:func:`run_child`), ends the command with the stage's
    exit status (130 or 143)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in args):
        print(usage.strip() + "\n\n" + OVERRIDES_HELP)
        raise SystemExit(0)
    install_stop_handlers()
    try:
        return run(args)
    except KeyboardInterrupt as err:
        raise SystemExit(getattr(err, "exit_code", 130)) from None
    except Exception as err:
        if not _is_config_error(err):
            raise
        raise SystemExit(f"config error: {config_error_text(err)}") from None


#: What every controller's --help ends with: where its key=value overrides come from.
OVERRIDES_HELP = (
    "Overrides are key=value, as for `python -m recipe.fire_vla` (its --help lists the stages and the\n"
    "option groups; every key is typed in recipe/fire_vla/config.py), and go to every job it starts."
)


def _is_config_error(err: Exception) -> bool:
    """Hydra's and OmegaConf's errors for an override: unparsable, an unknown key or group, a wrong type."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    return isinstance(err, (HydraException, OmegaConfBaseException))


def config_error_text(err: Exception) -> str:
    """The first line of an override error, without Hydra's traceback advice or OmegaConf's key dump."""
    cause = err
    while cause.__cause__ is not None and str(cause.__cause__):  # Hydra wraps the OmegaConf error
        cause = cause.__cause__
    lines = [ln.strip() for ln in str(cause).splitlines() if ln.strip()]
    keep = [ln for ln in lines if not ln.startswith(("full_key:", "object_type=", "reference_type=", "Set the"))]
    return " ".join(keep[:2]) if keep else type(err).__name__
