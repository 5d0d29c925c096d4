"""Stage ``export``: the Hub folder of the chosen policy (model, processor, remote code, the
``metaworld.json`` camera, ``results.json``, ``learning_curve.png``) with its model card, rendered by
``spatialvla.hub`` (``metaworld_card``) from the run's measured files."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from .collect import collected_noise_m, demo_counts
from .evaluate import write_camera
from .records import COLLECT, COMMAND, FINAL_SEED, REPO_ROOT, TASKS
from .report import selection_text, training_text

TITLE = "SpatialVLA MetaWorld policy (small, from scratch)"
RESULT_FIELDS = ("success_rate", "ci95", "episodes", "successes", "mean_steps_to_success")


def card_path(export: Path) -> str:
    """The folder as the card's usage snippet names it: relative to the repository when inside it (the
    shipped ``examples/metaworld_policy``), so no machine's absolute path ends up in a shipped card."""
    try:
        return Path(export).resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(export)


def results_record(final: dict) -> dict:
    """``results.json`` of the Hub folder: per ``final`` run, the per-task numbers and how it was run."""
    return {
        name: {
            "tasks": {t: {k: r[k] for k in RESULT_FIELDS} for t, r in report["tasks"].items()},
            "execution": report["execution"],
            "blank_image": report["blank_image"],
            "blank_depth": report.get("blank_depth", False),  # reports before --blank-depth lack it
            "seed": report["seed"],
        }
        for name, report in final.items()
    }


def collection_record(work: Path) -> dict:
    """How the run's demos were collected and where it was tested (``metaworld_card``'s ``collection``)."""
    keys = ("seed", "camera", "crop", "image_size", "max_steps")
    return {
        **{k: COLLECT[k] for k in keys},
        "action_noise_m": collected_noise_m(work),
        "eval_seed": FINAL_SEED,
    }


def card_fields(
    work: Path,
    final: dict,
    budget: dict,
    command: str,
    training: str,
    limitations: Sequence[str] = (),
    note: str = "",
    curve: bool = True,
) -> dict:
    """The model card's fields (``spatialvla.hub.render_model_card`` keywords) of a run: its ``final``
    results, ``command`` (the reproduction command), the collected data, ``budget``, ``training``
    (``training_text``), the validation choice, ``limitations`` (bullets before the recipe's standard
    ones), ``note`` (markdown under the card's Provenance heading) and, with ``curve``, the learning curve."""
    from spatialvla.hub import metaworld_card
    from spatialvla.sim.tasks import task_instruction

    fields = metaworld_card(
        results=results_record(final),
        command=command,
        demos=demo_counts(),
        collection=collection_record(work),
        budget=budget,
        training=training,
        selection=selection_text(work),
        limitations=limitations,
        instruction=task_instruction(TASKS[0]),
        curve="learning_curve.png" if curve else None,
    )
    if note.strip():
        fields["provenance"] = note.strip()
    return fields


def stage_export(
    work: Path,
    policy: Path,
    final: dict,
    export: Path,
    budget: dict,
    command: str = COMMAND,
    training: str | None = None,
    note: str = "",
    limitations: Sequence[str] = (),
) -> Path:
    """The Hub folder of ``policy`` at ``export`` (replaced), with the card of ``card_fields``
    (``training`` defaults to ``training_text(work, {})``), ``metaworld.json``, ``results.json`` and the
    run's ``learning_curve.png`` (when the curve stage drew it)."""
    from transformers import AutoModel, AutoProcessor

    from spatialvla.hub import save_hub_folder

    training = training_text(work, {}) if training is None else training
    curve = work / "learning_curve.png"
    fields = card_fields(work, final, budget, command, training, limitations, note, curve.exists())
    model = AutoModel.from_pretrained(str(policy), trust_remote_code=True).eval()
    processor = AutoProcessor.from_pretrained(str(policy), trust_remote_code=True)
    if export.exists():
        shutil.rmtree(export)
    save_hub_folder(model, processor, export, title=TITLE, repo_id=card_path(export), **fields)
    from .views import Views

    write_camera(export, views=Views.of_run(work))
    (export / "results.json").write_text(json.dumps(results_record(final), indent=2))
    if curve.exists():
        shutil.copy(curve, export / "learning_curve.png")
    return export
