"""What the ablation study compares: the tasks, the two data setups, the pre-training variants and the
post-training comparisons, and their labels in the report."""

from __future__ import annotations

from dataclasses import dataclass

from ..metaworld.records import COLLECT

STUDY_TASKS = ("reach", "button-press-topdown", "drawer-close")
EVAL_SEED = 0
EPISODES = 50
NEW_KEY = "newrobot"


@dataclass(frozen=True)
class Setup:
    """Where demos come from: the camera (``crop`` of the rendered frame, fractions (top, left, height,
    width)), the robot's largest step (metres) and the demos per task (``spatialvla-collect --episodes``)."""

    camera: str
    crop: tuple[float, float, float, float] | None
    action_scale_m: float
    episodes: tuple[str, ...]


PRETRAIN_SETUP = Setup("corner4", COLLECT["crop"], 0.01, ("140", "reach=220"))
NEW_SETUP = Setup("corner3", (0.08, 0.22, 0.68, 0.68), 0.015, ("20",))


@dataclass(frozen=True)
class Study:
    """The tasks every run is evaluated on, the pre-training setup and the new setup of the post-training
    runs (a smaller study, e.g. a test's, changes these and nothing else)."""

    tasks: tuple[str, ...] = STUDY_TASKS
    pretrain: Setup = PRETRAIN_SETUP
    new: Setup = NEW_SETUP


DEFAULT_STUDY = Study()


#: pre-training variants: extra ``pretrain`` options (everything else identical)
VARIANTS: dict[str, list[str]] = {
    "gaussian": [],
    "linear256": ["--grid", "linear256"],
    "no_ego3d": ["--no_ego3d"],
    "uniform": ["--grid", "uniform"],
    "quantile": ["--grid", "quantile"],
}
ADAPTATIONS = ("lora_adapt", "lora_old_grids", "scratch")
LABELS = {
    "gaussian": "Gaussian grids (paper)",
    "linear256": "linear 256 bins",
    "no_ego3d": "no Ego3D",
    "uniform": "uniform grids",
    "quantile": "quantile grids",
    "lora_adapt": "LoRA + spatial embedding adaptation",
    "lora_old_grids": "LoRA, old grids",
    "scratch": "from scratch",
}
