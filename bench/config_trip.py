"""The config's trip (issue 33): which project modules a training command's config passes through,
in call order, from ``__main__.train`` down to the worker group, and two counts: how often it goes
back into a module it had already left, and how often it enters ``pipeline.py`` from outside it.

``python bench/config_trip.py [OVERRIDES]`` from a checkout's root (default: a smoke GRPO job on an
empty temp run dir, so the SFT stage runs first). A call counts when one of its arguments is the
job config or one of its sections (a dataclass's generated ``__init__``, a copy being made, does
not); the trip ends where the worker group would start Ray (stubbed).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile

sys.path.insert(0, os.getcwd())  # the checkout being measured, not an installed copy


class _Arrived(Exception):
    """Raised where the worker group would start: the config has reached the workers."""


def trip(overrides: list[str]) -> tuple[list[str], dict]:
    """``(modules the config entered, in order, consecutive repeats merged; the counts)``. A module
    is *re-entered* when a call takes the config into it while none of its frames is running (the
    trip had left it); pipeline.py is *entered* when a call reaches it from outside it."""
    from recipe.fire_vla import __main__ as entry
    from recipe.fire_vla import config as C
    from recipe.fire_vla.engine.workers import group

    sections = tuple(t for t in vars(C).values() if isinstance(t, type) and dataclasses.is_dataclass(t))
    cfg = C.as_config(C.compose_config(overrides))
    modules: list[str] = []
    stack: list[tuple[int, str]] = []  # the running frames that hold the config: (frame id, module)
    seen: set[str] = set()
    counts = {"back_into_a_module_left": 0, "pipeline_entries": 0, "re_entered": []}

    def is_config(value) -> bool:
        return isinstance(value, sections) or type(value).__name__.endswith("Role")

    def profile(frame, event, _arg):
        if event == "return" and stack and stack[-1][0] == id(frame):
            stack.pop()
            return
        if event != "call":
            return
        name = frame.f_globals.get("__name__", "")
        if frame.f_code.co_filename == "<string>":  # a dataclass's generated __init__: a copy being made
            return
        if not name.startswith(("recipe.", "fire_plugin")) or not any(is_config(v) for v in frame.f_locals.values()):
            return
        running = {m for _, m in stack}
        if name in seen and name not in running:
            counts["back_into_a_module_left"] += 1
            counts["re_entered"].append(f"{name}.{frame.f_code.co_name} (from {stack[-1][1] if stack else '-'})")
        counts["pipeline_entries"] += name.endswith(".pipeline") and name not in running
        seen.add(name)
        stack.append((id(frame), name))
        if not modules or modules[-1] != name:
            modules.append(name)

    def arrived(self, *args, **kwargs):
        raise _Arrived

    group.WorkerGroup.__init__ = arrived
    sys.setprofile(profile)
    try:
        entry.train(cfg)
    except _Arrived:
        pass
    finally:
        sys.setprofile(None)
    return modules, counts


def main() -> None:
    run_dir = tempfile.mkdtemp(prefix="config-trip-")
    overrides = sys.argv[1:] or ["preset=smoke", "algorithm=grpo", "trainer.updates=1", "sft.max_steps=1"]
    modules, counts = trip([f"run_dir={run_dir}", *overrides])
    for name in modules:
        print("  " + name)
    print({"modules_in_order": len(modules), **counts})


if __name__ == "__main__":
    main()
