"""MetaWorld task names and instructions (no simulator state; importing MetaWorld only when a name is checked)."""

from __future__ import annotations

__all__ = ["TASK_INSTRUCTIONS", "metaworld_env_name", "task_instruction", "require_metaworld"]

#: Instructions as LeRobot's MetaWorld config words them (short task names, without "-v3").
TASK_INSTRUCTIONS: dict[str, str] = {
    "reach": "Reach a goal position",
    "push": "Push the puck to a goal",
    "pick-place": "Pick and place a puck to a goal",
    "door-open": "Open a door with a revolving joint",
    "drawer-open": "Open a drawer",
    "drawer-close": "Push and close a drawer",
    "button-press-topdown": "Press a button from the top",
    "peg-insert-side": "Insert a peg sideways",
    "window-open": "Push and open a window",
    "window-close": "Push and close a window",
}


def require_metaworld():
    """``(metaworld, mujoco)``; ImportError naming the extra when they are not installed."""
    try:
        import metaworld  # noqa: F401
        import mujoco  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("the MetaWorld environment needs the [sim] extra: pip install -e '.[sim]'") from err
    import metaworld
    import mujoco

    return metaworld, mujoco


def metaworld_env_name(task: str) -> str:
    """``reach`` -> ``reach-v3`` (MetaWorld's name); raises with the valid names for an unknown task."""
    metaworld, _ = require_metaworld()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    name = task if task.endswith("-v3") else f"{task}-v3"
    if name not in ALL_V3_ENVIRONMENTS:
        valid = sorted(n[: -len("-v3")] for n in ALL_V3_ENVIRONMENTS)
        raise ValueError(f"unknown MetaWorld task {task!r}; valid tasks: {', '.join(valid)}")
    return name


def task_instruction(task: str) -> str:
    """The instruction of a task (LeRobot's wording where known, else the task name in words)."""
    short = task[: -len("-v3")] if task.endswith("-v3") else task
    return TASK_INSTRUCTIONS.get(short, short.replace("-", " ").capitalize())
