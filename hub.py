"""Hub packaging: save a model + processor as a self-contained ``trust_remote_code`` folder with its card.

``save_pretrained`` of the model and the processor already copies the Hub files (the defining module and,
recursively, its relative imports) and writes ``auto_map`` into ``config.json`` / ``processor_config.json``.
This module adds the model card (a Hugging Face Hub ``README.md``: YAML metadata, a usage snippet that runs
as written, results, training data and budget, limitations) and one call that does all three:

* :func:`save_hub_folder` saves model + processor + card;
* :func:`write_model_card` (re)writes only the card of a saved folder from its JSON files, weights untouched;
* :func:`render_model_card` is the card text; :func:`results_table` its results table;
* :func:`metaworld_card` the card fields of a policy trained and evaluated in MetaWorld.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "HUB_FILES",
    "METAWORLD_LIMITATIONS",
    "metaworld_card",
    "render_model_card",
    "results_table",
    "save_hub_folder",
    "slot_summary",
    "write_model_card",
]

#: The ``trust_remote_code`` files a saved checkpoint folder holds. ``save_pretrained`` copies each defining
#: module and, recursively, its relative imports; these import each other only relatively.
HUB_FILES = (
    "configuration_spatialvla.py",
    "modeling_spatialvla.py",
    "processing_spatialvla.py",
    "action_tokenizer.py",
    "ego3d.py",
    "depth_zoe.py",
    "validation.py",
    "conventions.py",
    "token_layout.py",
    "checkpoint_spatialvla.py",
    "decoding_spatialvla.py",
    "masks_spatialvla.py",
    "inputs_spatialvla.py",
    "normalization.py",
    "grid_adaptation.py",
    "outputs_spatialvla.py",
)

PAPER_URL = "https://arxiv.org/abs/2501.15830"

_CITATION = """```bibtex
@article{qu2025spatialvla,
  title   = {SpatialVLA: Exploring Spatial Representations for Visual-Language-Action Model},
  author  = {Qu, Delin and Song, Haoming and Chen, Qizhi and Wang, Dong and Yao, Yuanqi and others},
  journal = {arXiv preprint arXiv:2501.15830},
  year    = {2025}
}
```"""

#: results-table columns besides the main run: (key in the results mapping, column label)
_COMPARED_RUNS = (
    ("last", "last checkpoint"),
    ("receding", "receding horizon k=2"),
    ("ensemble", "temporal ensemble"),
    ("blank", "constant image"),
    ("blank_depth", "constant depth"),
    ("blank_both", "constant image + depth"),
)


def slot_summary(layout) -> str:
    """One line describing an ``ActionTokenLayout``: ``"130 (translation 64 / rotation 64 / gripper 2)"``,
    or ``"256 shared by the 7 slots x / y / ... / gripper"`` when every slot uses the same ids."""
    lo, hi = layout.id_span
    if len(set(layout.slot_ranges)) == 1:
        return f"{hi - lo} shared by the {layout.tokens_per_step} slots {' / '.join(layout.slot_names)}"
    slots = " / ".join(f"{n} {size}" for n, size in zip(layout.slot_names, layout.slot_sizes))
    return f"{hi - lo} ({slots})"


def results_table(results: Mapping[str, Any]) -> str:
    """Markdown table of a ``results.json``-shaped mapping: one row per task of ``results["main"]``.

    ``results[name] = {"tasks": {task: {"successes", "episodes", "ci95": [lo, hi],
    "mean_steps_to_success"}}}``; ``main`` gives the success, Wilson interval and mean steps columns, every
    other known entry present (``last``, ``receding``, ``ensemble``, ``blank``, ``blank_depth``,
    ``blank_both``) one ``successes/episodes`` column ("-" for a task it did not run)."""
    main = results["main"]["tasks"]
    n_main = _episodes(results["main"])
    compared = [(key, label) for key, label in _COMPARED_RUNS if results.get(key)]
    head = [f"success ({n_main} episodes)", "Wilson 95%", "mean steps to success"]
    head += [f"{label} ({_episodes(results[key])} ep.)" for key, label in compared]
    lines = ["| task | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for task, r in main.items():
        lo, hi = r["ci95"]
        steps = r.get("mean_steps_to_success")
        cells = [
            f"{r['successes']}/{r['episodes']} = {r['successes'] / r['episodes']:.2f}",
            f"[{lo:.2f}, {hi:.2f}]",
            "-" if steps is None else f"{steps:.0f}",
        ]
        for key, _ in compared:
            other = results[key]["tasks"].get(task)
            cells.append("-" if other is None else f"{other['successes']}/{other['episodes']}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _episodes(run: Mapping[str, Any]) -> int:
    """Episodes per task of one evaluation (its first task's count)."""
    return int(next(iter(run["tasks"].values()))["episodes"])


def _usage_snippet(
    repo_id: str, unnorm_key: str | None, instruction: str, chunk: int, num_tokens: int, sensor_depth: bool
) -> str:
    """The card's Python snippet: load, one frame, one chunk; it runs as written (a grey placeholder
    frame stands for the camera image; with ``sensor_depth`` a flat depth map and K come with it)."""
    key = json.dumps(unnorm_key)  # a double-quoted Python string (or None)
    lines = [
        "import numpy as np",
        "import torch",
        "from PIL import Image",
        "from transformers import AutoModel, AutoProcessor",
        "",
        f"path = {json.dumps(repo_id)}  # this folder, or its Hub repo id",
        "processor = AutoProcessor.from_pretrained(path, trust_remote_code=True)",
        "model = AutoModel.from_pretrained(path, trust_remote_code=True).eval()",
        "",
        "image = Image.fromarray(np.full((224, 224, 3), 127, np.uint8))  # your RGB camera frame",
    ]
    if sensor_depth:
        lines += [
            "depth_m = np.full((224, 224), 1.2, np.float32)  # its metric depth in metres, 0 = no reading",
            "K = np.array([[220.0, 0.0, 112.0], [0.0, 220.0, 112.0], [0.0, 0.0, 1.0]], np.float32)  # pixels of `image`",
            f"inputs = processor(images=[image], text=[{json.dumps(instruction)}], depth=[depth_m], intrinsic=[K],",
            f"                   unnorm_key={key})",
        ]
    else:
        lines.append(
            f"inputs = processor(images=[image], text=[{json.dumps(instruction)}], unnorm_key={key})"
        )
    lines += [
        "with torch.no_grad():",
        f"    out = model.predict_action(**inputs, processor=processor, unnorm_key={key})",
        f"actions = out.actions  # (1, {chunk}, 7) un-normalised; out.action_token_ids: (1, {num_tokens})",
    ]
    return "\n".join(lines)


def render_model_card(
    *,
    title: str,
    repo_id: str,
    layout,
    chunk: int,
    attention_mode: str,
    use_vision_zoe: bool,
    unnorm_keys: Sequence[str],
    use_ego3d: bool = True,
    ego3d_sampling: tuple[int, int] | None = None,
    summary: str = "",
    instruction: str = "pick up the cup",
    usage_note: str = "",
    results: Mapping[str, Any] | None = None,
    results_setting: str = "",
    training_data: str = "",
    limitations: Sequence[str] = (),
    provenance: str = "",
    license: str = "mit",
    extra_tags: Sequence[str] | None = None,
) -> str:
    """The ``README.md`` text of a model folder: YAML metadata, what it is, a usage snippet that runs as
    written, and (when given) results, training data and budget, limitations.

    ``layout``: the checkpoint's ``ActionTokenLayout``; ``ego3d_sampling``: ``(ego3d_patch_reso,
    patch_size)``, named in the depth row; ``summary``: markdown after the one-line description;
    ``instruction``: the snippet's instruction; ``usage_note``: markdown after the snippet; ``results``: a
    ``results.json``-shaped mapping (:func:`results_table`) described by ``results_setting``;
    ``training_data``: markdown of the data, recipe and budget; ``limitations``: one bullet each;
    ``provenance``: extra markdown under its own heading."""
    shared = len(set(layout.slot_ranges)) == 1
    ego3d = "Ego3D position encoding from depth" if use_ego3d else "without the Ego3D position encoding"
    grids = "linear per-dimension action bins" if shared else "adaptive Gaussian action grids"
    num_tokens = layout.tokens_per_step * chunk
    parts = [
        _front_matter(license, extra_tags),
        f"# {title}",
        f"A [SpatialVLA]({PAPER_URL}) vision-language-action policy (PaliGemma2-style SigLIP + Gemma2, {ego3d}, "
        f"{grids}: {layout.tokens_per_step} tokens per action step, chunks of {chunk} steps of 7-DoF "
        "end-effector actions `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, gripper 1 = open)."
        + (f" {summary.strip()}" if summary.strip() else ""),
        "## Usage",
        "```python\n"
        + _usage_snippet(
            repo_id,
            unnorm_keys[0] if unnorm_keys else None,
            instruction,
            chunk,
            num_tokens,
            sensor_depth=not use_vision_zoe and use_ego3d,
        )
        + "\n```",
        usage_note.strip() or _default_usage_note(use_vision_zoe, use_ego3d),
    ]
    if results is not None:
        parts += [
            "## Results",
            (results_setting.strip() + "\n\n" if results_setting.strip() else "") + results_table(results),
        ]
    if training_data.strip():
        parts += ["## Training data and budget", training_data.strip()]
    if limitations:
        parts += ["## Limitations", "\n".join(f"- {item.strip()}" for item in limitations)]
    if provenance.strip():
        parts += ["## Provenance", provenance.strip()]
    parts += [
        "## Model details",
        _details_table(layout, chunk, attention_mode, use_vision_zoe, use_ego3d, ego3d_sampling, unnorm_keys),
        _CONVENTIONS,
        "## Citation",
        _CITATION,
    ]
    return "\n\n".join(parts) + "\n"


def _front_matter(license: str, extra_tags: Sequence[str] | None) -> str:
    tags = ["robotics", "vision-language-action", "spatialvla", "paligemma2", "ego3d", *(extra_tags or [])]
    lines = ["---", "library_name: transformers", "pipeline_tag: robotics", f"license: {license}", "tags:"]
    return "\n".join(lines + [f"- {t}" for t in dict.fromkeys(tags)] + ["---"])


def _default_usage_note(use_vision_zoe: bool, use_ego3d: bool) -> str:
    if not use_ego3d:
        return "This variant has no Ego3D position encoding: depth and intrinsics are optional and unused."
    if use_vision_zoe:
        return (
            "With an RGB-D camera pass `depth=[depth_m]` (metres, registered to the image) and `intrinsic=[K]` "
            "(3x3, pixels of the image) to the processor: the built-in ZoeDepth is then not run."
        )
    return (
        "This folder has no depth model: every image needs its metric depth (`depth=`, metres, registered to "
        "the image) and its intrinsics (`intrinsic=`, 3x3 in the image's pixels)."
    )


def _details_table(
    layout, chunk, attention_mode, use_vision_zoe, use_ego3d, ego3d_sampling, unnorm_keys
) -> str:
    if not use_ego3d:
        depth = "not used: no Ego3D position encoding (the ablation variant)"
    elif use_vision_zoe:
        depth = "built-in ZoeDepth (frozen) or sensor depth"
    else:
        depth = "sensor depth only (no depth model)"
    if use_ego3d and ego3d_sampling is not None:
        reso, patch = ego3d_sampling
        depth += f"; Ego3D back-projects {reso} x {reso} block-mean depths per {patch} px patch ({patch // reso} px blocks)"
    rows = [
        ("action tokens", slot_summary(layout)),
        ("action chunk", f"{chunk} steps x 7 DoF `[dx, dy, dz, droll, dpitch, dyaw, gripper]`"),
        ("attention", attention_mode),
        ("depth", depth),
        ("statistics keys (`unnorm_key`)", ", ".join(f"`{k}`" for k in unnorm_keys) or "(none)"),
    ]
    return "\n".join(["| field | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)])


_CONVENTIONS = """The model composes transformers' own `SiglipVisionModel`, `Gemma2` and `ZoeDepthForDepthEstimation`
classes; the Python files of this folder are its `trust_remote_code` modules. Three choices keep the
released numerics and files:

- the input embeddings of the action tokens come from their own `spatial_embed_tokens` table (the text
  table stays frozen in pre-training), and the output head is not tied to the input embeddings;
- attention is eager by default: Gemma2 softcaps its attention logits, and eager attention reproduces the
  released numbers bit for bit (`attn_implementation={"vision_config": "sdpa"}` speeds up the vision tower);
- the weight file keeps the released flat names (`vision_tower.*`, `multi_modal_projector.*`,
  `language_model.*`, ...), so this folder and the authors' checkpoints load the same way."""


#: limitations every MetaWorld policy of this recipe shares; :func:`metaworld_card` lists them after the
#: derived and the caller's own
METAWORLD_LIMITATIONS = (
    "Simulation only: MetaWorld's Sawyer arm seen by one fixed camera with the simulator's exact depth. "
    "Another camera, robot or a real scene needs demonstrations from it and fine-tuning.",
    "Rotation is not controlled (the Sawyer's orientation is fixed): the roll / pitch / yaw outputs carry "
    "no meaning.",
    "No depth model in the folder: it needs metric depth and intrinsics with every image.",
    "One training seed: how far another seed of the recipe lands is not measured. A rerun retraces the "
    "weights bit for bit only on a CPU whose kernels round the same way (same torch build and kernel level).",
)


def metaworld_card(
    *,
    results: Mapping[str, Any],
    command: str,
    demos: Mapping[str, int],
    collection: Mapping[str, Any],
    budget: Mapping[str, Any],
    training: str,
    selection: str,
    limitations: Sequence[str] = (),
    instruction: str | None = None,
    curve: str | None = "learning_curve.png",
    target: float = 0.8,
) -> dict[str, Any]:
    """Keyword arguments of :func:`render_model_card` / :func:`save_hub_folder` for a MetaWorld policy.

    ``results``: the folder's ``results.json`` mapping (``main`` = chunk execution on the held-out
    configurations, plus any compared runs); ``command``: the reproduction command; ``demos``: successful
    demos per task; ``collection``: ``seed``, ``camera``, ``crop`` (x0, y0, w, h fractions), ``image_size``
    (px), ``max_steps``, ``action_noise_m`` (metres per step), ``eval_seed``; ``budget``: measured seconds
    (``collect_s``, ``frames``, ``train_s``; ``trained_on``: machine descriptions); ``training``: the
    recipe sentence; ``selection``: the checkpoint-choice sentence; ``limitations``: bullets after the one
    derived from ``results`` (tasks below ``target``); ``instruction``: the usage snippet's instruction, the
    first task's training instruction (``spatialvla.sim.tasks.task_instruction``; default: its name);
    ``curve``: the folder's learning-curve image, shown under the training text (None: no image)."""
    main = results["main"]["tasks"]
    tasks = list(main)
    below = [
        f"{t} {r['successes'] / r['episodes']:.2f}"
        for t, r in main.items()
        if r["successes"] / r["episodes"] < target
    ]
    derived = [f"Below {target:.0%} held-out success: {', '.join(below)}."] if below else []
    noise_mm = float(collection["action_noise_m"]) * 1000
    data = (
        f"{sum(demos.values())} successful scripted-expert demos "
        f"({', '.join(f'{t} {n}' for t, n in demos.items())}) on MetaWorld MT1 training configurations of seed "
        f"{collection['seed']}; executed actions perturbed by {noise_mm:g} mm/step of noise, labels the expert's "
        f"clean action. Camera `{collection['camera']}`, workspace crop {tuple(collection['crop'])} (x0, y0, w, h "
        f"fractions) resized to {collection['image_size']} px, the simulator's metric depth and per-frame K."
    )
    return {
        "summary": f"Trained from scratch on one CPU for the MetaWorld tasks {', '.join(tasks)}, one model for "
        "all of them, the instruction telling them apart.",
        "instruction": instruction or tasks[0],
        "usage_note": _default_usage_note(False, True)
        + ' Closed loop in the simulator (`pip install "spatialvla[sim]"`): `spatialvla-eval --policy PATH '
        f"--tasks {' '.join(tasks)} --episodes 50 --seed {collection['eval_seed']}`.",
        "results": results,
        "results_setting": (
            f"MetaWorld MT1 held-out configurations of seed {collection['eval_seed']} (never used for "
            f"collection), {collection['max_steps']}-step limit, chunk execution (the whole chunk, then "
            "re-plan), Wilson 95% intervals. The other columns use the first episodes of the "
            "same configurations: receding horizon re-plans every 2 steps; the constant-image and "
            "constant-depth columns replace that input (the rest kept), which shows what the policy reads."
        ),
        "training_data": "\n\n".join(
            [
                data,
                training.strip(),
                selection.strip(),
                _budget_text(budget),
                f"Reproduction, from a clone of the `spatialvla` repository:\n\n```bash\n{command}\n```",
                *([f"![learning curve]({curve})"] if curve else []),
            ]
        ),
        "limitations": [*derived, *limitations, *METAWORLD_LIMITATIONS],
        "extra_tags": ["metaworld"],
    }


def _budget_text(budget: Mapping[str, Any]) -> str:
    """One sentence of measured seconds: collection, training, and where the training ran."""
    parts = []
    if "collect_s" in budget:
        frames = f" ({int(budget['frames']):,} frames)" if "frames" in budget else ""
        parts.append(f"collection {float(budget['collect_s']):,.0f} s{frames}")
    if "train_s" in budget:
        parts.append(f"training {float(budget['train_s']):,.0f} s")
    total = sum(float(budget[k]) for k in ("collect_s", "train_s") if k in budget)
    where = f" on {'; '.join(budget['trained_on'])}" if budget.get("trained_on") else ""
    if not parts:
        return ""
    return f"Budget: {', '.join(parts)} = {total / 60:.0f} minutes{where}."


def save_hub_folder(
    model, processor, folder: str | Path, *, title: str = "SpatialVLA", **card_kwargs
) -> Path:
    """Save ``model`` and ``processor`` into ``folder`` with the Hub files and a model card.

    ``card_kwargs``: :func:`render_model_card`'s (``repo_id`` defaults to the folder). Returns the folder,
    which loads with ``AutoModel`` / ``AutoProcessor.from_pretrained(folder, trust_remote_code=True)`` in a
    Python process where ``spatialvla`` is not importable."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _sync_token_layout(model, processor)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    write_model_card(folder, title=title, **card_kwargs)
    _check_auto_maps(folder)
    return folder


def write_model_card(folder: str | Path, *, title: str = "SpatialVLA", **card_kwargs) -> Path:
    """(Re)write ``folder/README.md`` from the folder's ``config.json`` and ``processor_config.json``
    (layout, chunk, depth source, statistics keys); the weights are not read. Returns the card's path."""
    from .token_layout import ActionTokenLayout

    folder = Path(folder)
    config = json.loads((folder / "config.json").read_text())
    proc = json.loads((folder / "processor_config.json").read_text())
    if not config.get("action_token_layout"):
        raise ValueError(
            f"{folder}/config.json has no action_token_layout: save the folder with save_hub_folder"
        )
    card = render_model_card(
        title=title,
        repo_id=card_kwargs.pop("repo_id", str(folder)),
        layout=ActionTokenLayout.from_dict(config["action_token_layout"]),
        chunk=int(proc["action_chunk_size"]),
        attention_mode=config.get("attention_mode", "causal"),
        use_vision_zoe=bool(config.get("use_vision_zoe", False)),
        use_ego3d=bool(config.get("use_ego3d", True)),
        ego3d_sampling=(int(config.get("ego3d_patch_reso", 2)), int(config["vision_config"]["patch_size"])),
        unnorm_keys=list(proc.get("statistics") or {}),
        **card_kwargs,
    )
    path = folder / "README.md"
    path.write_text(card)
    return path


def _sync_token_layout(model, processor):
    """The processor's ``ActionTokenLayout``, checked against the model and written into its config (so
    the saved ``config.json`` carries it); ``ValueError`` naming both sides when they disagree."""
    from .checkpoint_spatialvla import adopt_processor_layout

    return adopt_processor_layout(model.config, processor)


def _check_auto_maps(folder: Path) -> None:
    """Raise if a saved folder would not load through the Auto classes."""
    config = json.loads((folder / "config.json").read_text())
    proc = json.loads((folder / "processor_config.json").read_text())
    missing = [k for k in ("AutoConfig", "AutoModel") if k not in config.get("auto_map", {})]
    if "AutoProcessor" not in proc.get("auto_map", {}):
        missing.append("AutoProcessor")
    if missing:
        raise RuntimeError(f"saved folder {folder} lacks auto_map entries {missing}")
    missing_files = [name for name in HUB_FILES if not (folder / name).exists()]
    if missing_files:
        raise RuntimeError(f"saved folder {folder} lacks the Hub file(s) {missing_files}")
