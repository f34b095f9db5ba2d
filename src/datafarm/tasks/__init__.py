"""The three target tasks (plate, tray, sort): their objects, instructions and seeded initial scenes."""

from datafarm.tasks.scenes import (
    EVAL_SEED_START,
    INSTRUCTIONS,
    TASK_OBJECTS,
    TASKS,
    SceneSpec,
    WorkspaceConfig,
    evaluation_seeds,
    generation_seeds,
    is_evaluation_seed,
    sample_scene,
)

__all__ = [
    "EVAL_SEED_START",
    "INSTRUCTIONS",
    "TASKS",
    "TASK_OBJECTS",
    "SceneSpec",
    "WorkspaceConfig",
    "evaluation_seeds",
    "generation_seeds",
    "is_evaluation_seed",
    "sample_scene",
]
