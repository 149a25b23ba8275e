"""The registry of training stages: what each one reads and trains, and the class that runs it.

Every consumer (the ``train`` command, the trained ablations, tests) finds a stage here by its number;
the stage's module is imported only when that stage is used.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from dawn_model.train.loop import Task


@dataclass(frozen=True)
class Stage:
    number: int
    title: str
    reads: str  # what the stage trains on
    task: str  # "module:Class" of its Task

    def task_class(self) -> type[Task]:
        module, name = self.task.split(":")
        return getattr(importlib.import_module(module), name)


STAGES: dict[int, Stage] = {
    s.number: s
    for s in (
        Stage(1, "V-JEPA 2 video pretraining", "video (--data)", "dawn_model.train.stage1:Stage1Task"),
        Stage(2, "auto-encoder resampler", "encoder-level cache", "dawn_model.train.stage2:Stage2Task"),
        Stage(3, "world predictor", "resampler-level cache", "dawn_model.train.stage3:Stage3Task"),
        Stage(
            4,
            "joint world-action",
            "resampler-level cache (encoder-level for a model without resampler)",
            "dawn_model.train.stage4:Stage4Task",
        ),
    )
}


def stage(number: int) -> Stage:
    if number not in STAGES:
        raise ValueError(f"there is no training stage {number} (stages: {', '.join(map(str, STAGES))})")
    return STAGES[number]
