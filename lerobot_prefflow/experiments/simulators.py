"""Which simulator a preset's tasks run in (`Preset.env`): the stages that build them and the task names it knows.

`insertion` is this project's sim (`pipeline.Benchmark`); `metaworld` is LeRobot's Meta-World env
(`metaworld_pipeline.MetaworldBenchmark`), imported only when a preset asks for it.
"""

from __future__ import annotations

from .pipeline import Benchmark
from .presets import Preset

SIMULATORS = ("insertion", "metaworld")


def benchmark_class(preset: Preset) -> type[Benchmark]:
    if preset.env == "metaworld":
        from .metaworld_pipeline import MetaworldBenchmark

        return MetaworldBenchmark
    if preset.env != "insertion":
        raise ValueError(f"env={preset.env!r}: use one of {', '.join(SIMULATORS)}")
    return Benchmark


def checked_tasks(preset: Preset, tasks: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """`tasks` as the preset's simulator names them, or a ValueError listing the valid ones; for Meta-World also an
    ImportError / RuntimeError naming the extra or the MuJoCo pin, so a run fails before any work starts."""
    if preset.env == "metaworld":
        from .metaworld_pipeline import check_ready

        return check_ready(Preset(**{**preset.to_dict(), "tasks": tuple(tasks)}))
    from lerobot_prefflow.sim.tasks import TASKS

    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        raise ValueError(f"--tasks {unknown}: unknown task; choose from {', '.join(TASKS)}")
    return tuple(tasks)
