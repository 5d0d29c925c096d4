"""SpatialVLA checkpoint folders: the released weight names, the loading checks, model / processor agreement.

* Weight names (docs/DESIGN.md section 12): a checkpoint carries the released flat names
  (``vision_tower.*``, ``multi_modal_projector.*``, ``language_model.model.*``, ``language_model.lm_head.*``,
  ``vision_zoe_model.*`` with transformers 4.47's BEiT names, ``position_embedding_3d.*``,
  ``spatial_embed_tokens.*``). :func:`register_released_layout` registers their renaming to the module
  tree (``model.*`` + ``lm_head``) with transformers' ``register_checkpoint_conversion_mapping``, so
  ``from_pretrained`` loads them and ``save_pretrained`` writes them back (its ``save_original_format``);
  the library's own ``BeitBackbone`` mapping renames the 4.47 BEiT names.
* Loading checks: :func:`check_checkpoint_folder` (before the weights are read: ``config.json``, complete
  safetensors files, no pickle) and :func:`adopt_folder_layout` (after: ``processor_config.json`` next to
  the weights agrees with ``config.json``; a released ``config.json`` takes its action-token layout from
  the folder's bin policy).
* Model / processor agreement: :func:`check_processor` (every field both sides hold) and
  :func:`processor_layout` / :func:`adopt_processor_layout` (the action-token layout, checked and written
  into the config). The model itself never parses or inspects a processor.

A ``trust_remote_code`` Hub file: only public transformers imports and relative imports.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

from .action_tokenizer import build_action_tokenizer
from .token_layout import ActionTokenLayout
from .validation import check_weights_folder, local_folder, require_json_file

__all__ = [
    "RELEASED_PREFIX_RENAMES",
    "adapter_regrid",
    "adopt_folder_layout",
    "adopt_processor_layout",
    "check_checkpoint_folder",
    "check_processor",
    "folder_action_grids",
    "processor_layout",
    "regrid_action_rows",
    "register_released_layout",
]

#: released flat name prefix -> module-tree prefix of ``SpatialVLAForConditionalGeneration`` (regex, in order;
#: one pattern for the base-model parts, so it applies whichever optional parts a config has)
RELEASED_PREFIX_RENAMES = (
    ("^language_model.lm_head", "lm_head"),
    # to ``model.language_model.model.*``, which the base model's own ``language_model.model`` ->
    # ``language_model`` renaming (scoped to ``model.``) finishes; mapping the whole prefix here too would
    # apply that renaming twice and save ``language_model.model.model.*`` (the library's llava mappings alike)
    ("^language_model", "model.language_model"),
    (
        "^(vision_tower|multi_modal_projector|vision_zoe_model|position_embedding_3d|spatial_embed_tokens)",
        r"model.\1",
    ),
    # the released SigLIP names keep the 4.x ``vision_model`` level that 5.x's SiglipVisionModel dropped (the
    # library's own renaming loads them, but save_pretrained of a composite model does not put it back). After
    # the line above, so that save (which reverses the list) adds the level before the ``model.`` prefix goes
    ("^model.vision_tower.vision_model", "model.vision_tower"),
)


def register_released_layout(head_class: str, base_class: str) -> None:
    """Register the released weight names for ``head_class`` (``model`` + ``lm_head``) and ``base_class``
    (the base model: only ``language_model.model`` -> ``language_model``) with transformers' public
    ``register_checkpoint_conversion_mapping`` (reversed by ``save_pretrained``). The 4.47 BEiT names inside
    ``vision_zoe_model`` are renamed by the library's own ``BeitBackbone`` mapping (scoped to that module);
    :data:`depth_zoe.ZOEDEPTH_KEY_MAPPING` is the same renaming for a standalone ``key_mapping=``."""
    from transformers.conversion_mapping import register_checkpoint_conversion_mapping
    from transformers.core_model_loading import WeightRenaming

    head = [WeightRenaming(source_patterns=s, target_patterns=t) for s, t in RELEASED_PREFIX_RENAMES]
    base = [WeightRenaming(source_patterns="^language_model.model", target_patterns="language_model")]
    register_checkpoint_conversion_mapping(head_class, head, overwrite=True)
    register_checkpoint_conversion_mapping(base_class, base, overwrite=True)


# ----------------------------------------------------------------------------------------------------
# Loading checks
# ----------------------------------------------------------------------------------------------------


def check_checkpoint_folder(path: Any, what: str, kwargs: dict) -> Path | None:
    """The local folder ``path`` names (None for a Hub repo id or no path), checked before the weights are read:
    ``config.json`` exists and parses (unless ``kwargs`` passes a config) and the weights are complete
    safetensors files (``validation.check_weights_folder``; pickle weight files are refused)."""
    if path is None:  # from_pretrained(None, config=..., state_dict=...): nothing on disk to check
        return None
    folder = local_folder(path, what, kwargs)
    if folder is None:
        return None
    if kwargs.get("use_safetensors", True) is False:
        raise ValueError("use_safetensors=False would unpickle weight files: only safetensors are loaded")
    weights = folder / (kwargs.get("subfolder") or "")
    if kwargs.get("config") is None:
        require_json_file(weights, "config.json", ", so it is not a SpatialVLA checkpoint folder")
    check_weights_folder(weights)
    return folder


def _read_json(path: Path) -> dict | None:
    """``path`` parsed as JSON, None when there is no such file; ``ValueError`` naming a corrupt one."""
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"corrupt {path}: {err}") from None


def adopt_folder_layout(config, folder: str | os.PathLike, subfolder: str = "") -> None:
    """After loading from a local ``folder``: its ``processor_config.json`` (if any) must agree with
    ``config`` (action chunk size, image size, ``<image>`` tokens, the action-token layout of its bin
    policy); a ``config`` without a layout (a released ``config.json``) takes the bin policy's."""
    path = Path(folder) / (subfolder or "") / "processor_config.json"
    saved = _read_json(path)
    if saved is None:
        return
    _check_folder_processor_config(config, path, saved)
    if saved.get("bin_policy") is None:
        return
    tokenizer = build_action_tokenizer(saved["bin_policy"], saved.get("action_config"))
    layout = tokenizer.token_layout(config.action_token_begin_idx)
    stored = config.get_action_token_layout(fallback="none")
    layout.check_matches(stored, f"{path} (bin_policy)", "config.json (action_token_layout)")
    if tokenizer.vocab_size != config.spatial_token_num:
        raise ValueError(
            f"{path} (bin_policy) has {tokenizer.vocab_size} action tokens, config.json has "
            f"spatial_token_num={config.spatial_token_num}: model and processor do not belong together"
        )
    if stored is None:
        config.set_action_token_layout(layout)


def _check_folder_processor_config(config, path: Path, saved: dict) -> None:
    """``processor_config.json`` next to the weights vs ``config.json``: chunk size, image size, the
    number of ``<image>`` tokens, camera views and the robot-state dimension (the legacy ``preprocessor_config.json`` holds the image processor)."""
    image = saved.get("image_processor")
    if not isinstance(image, dict):
        image = _read_json(path.with_name("preprocessor_config.json"))
    image = image if isinstance(image, dict) else {}
    vision = config.vision_config
    size = image.get("size") if isinstance(image.get("size"), dict) else {}
    checks = [
        ("action_chunk_size", saved.get("action_chunk_size"), config.action_chunk_size, "action_chunk_size"),
        ("image size", size.get("height"), int(vision.image_size), "vision_config.image_size"),
        (
            "image_seq_length",
            image.get("image_seq_length"),
            _image_tokens(config),
            "(image_size / patch_size)^2",
        ),
        ("camera views", len(saved["camera_names"]) if saved.get("camera_names") else None,
         getattr(config, "num_views", 1), "num_views"),
        ("robot-state dimension", saved.get("state_dim"), getattr(config, "state_dim", 0), "state_dim"),
    ]  # fmt: skip
    problems = [
        f"{what}: {path.name} {mine} vs config.json {theirs} ({field})"
        for what, mine, theirs, field in checks
        if mine is not None and int(mine) != int(theirs)
    ]
    if problems:
        raise ValueError(
            f"{path.parent}: processor and model configs disagree:\n  - " + "\n  - ".join(problems)
        )


def _image_tokens(config) -> int:
    vision = config.vision_config
    return (int(vision.image_size) // int(vision.patch_size)) ** 2


def folder_action_grids(path_or_repo, hub_kwargs: dict | None = None) -> tuple[dict, dict | None] | None:
    """``(bin_policy, action_config)`` of the ``processor_config.json`` of a local folder or Hub repo; None
    when it has no such file or no bin policy."""
    if path_or_repo is None or str(path_or_repo) == "":
        return None
    folder = Path(path_or_repo)
    if folder.is_dir():
        saved = _read_json(folder / "processor_config.json")
    else:
        from transformers.utils import cached_file

        resolved = cached_file(
            str(path_or_repo), "processor_config.json", _raise_exceptions_for_missing_entries=False,
            **(hub_kwargs or {}),
        )  # fmt: skip
        saved = None if resolved is None else _read_json(Path(resolved))
    if saved is None or saved.get("bin_policy") is None:
        return None
    return saved["bin_policy"], saved.get("action_config")


def adapter_regrid(current_grids, adapter, name_or_path, hub_kwargs: dict | None = None):
    """``(old_tokenizer, new_tokenizer)`` to re-grid a base model with before loading a LoRA ``adapter``
    folder, or None when its grids are the base model's (or unknown: a ``UserWarning``).

    The adapter's grids are the ``bin_policy`` of its ``processor_config.json``; the base model's are
    ``current_grids`` (``(bin_policy, action_config)`` of its last re-gridding) or else those of the
    ``processor_config.json`` of ``name_or_path``. ``ValueError`` (saying to merge the run instead) when the
    adapter has grids and the base model's cannot be found.
    """
    theirs = folder_action_grids(adapter, hub_kwargs)
    if theirs is None:
        warnings.warn(
            f"{adapter} has no processor_config.json with a bin_policy: cannot check that this adapter was "
            "trained on the base model's action grids (a spatialvla.train.finetune output folder has one)",
            UserWarning,
            stacklevel=4,
        )
        return None
    current = current_grids or folder_action_grids(name_or_path, hub_kwargs)
    if current is None:
        raise ValueError(
            f"cannot tell which action grids the base model ({name_or_path!r}) was trained on (no "
            f"processor_config.json with a bin_policy there), so the adapter {adapter} cannot be loaded "
            "onto it safely: merge the run instead (python -m spatialvla.train.merge_lora --adapter "
            f"{adapter} --base BASE --out MERGED) and load the merged folder"
        )
    if current[0] == theirs[0]:
        return None
    return build_action_tokenizer(*current), build_action_tokenizer(*theirs)


def regrid_action_rows(model, old_tokenizer, new_tokenizer) -> None:
    """Spatial embedding adaptation (docs/DESIGN.md section 5) of ``model``'s action rows, in place.

    The input rows (``spatial_embed_tokens`` ``(V, hidden)``) and the output-head rows of the action tokens
    (``lm_head.weight[begin : begin + V]``) become ``old_tokenizer.adapt_embeddings(new_tokenizer, rows)``:
    trilinear interpolation at the new cells' centroids (both ``SpatialActionTokenizer`` s with the model's
    ``spatial_token_num`` tokens). Deterministic, so a LoRA adapter stores only the trained input table and
    the head rows are redone at load (``load_adapter``, ``train/merge_lora.py``) exactly as
    ``train/finetune.py --adapt_grids`` did before training. Call it under ``torch.no_grad()``.
    """
    n = int(model.config.spatial_token_num)
    for side, tokenizer in (("old", old_tokenizer), ("new", new_tokenizer)):
        if int(tokenizer.vocab_size) != n:
            raise ValueError(
                f"the {side} grids have {tokenizer.vocab_size} action tokens, the model {n} "
                "(config.spatial_token_num): re-gridding keeps the number of action tokens"
            )
    table = model.spatial_embed_tokens.weight
    table.copy_(old_tokenizer.adapt_embeddings(new_tokenizer, table))
    head = model.get_output_embeddings().weight
    rows = slice(model.config.action_token_begin_idx, model.config.action_token_begin_idx + n)
    head[rows] = old_tokenizer.adapt_embeddings(new_tokenizer, head[rows])


# ----------------------------------------------------------------------------------------------------
# Model / processor agreement
# ----------------------------------------------------------------------------------------------------


def check_processor(config, processor) -> None:
    """Raise ``ValueError`` listing every disagreement between ``processor`` and a model ``config``: number
    of action tokens, first action-token id, action chunk size T, image size, number of ``<image>`` tokens,
    camera views, robot-state dimension, the ``<image>`` id, and a tokenizer larger than the vocabulary (each naming both sides)."""
    vision = config.vision_config
    checks = [
        ("action tokens", getattr(getattr(processor, "action_tokenizer", None), "vocab_size", None),
         config.spatial_token_num, "spatial_token_num"),
        ("first action-token id", getattr(processor, "action_token_begin_idx", None),
         config.action_token_begin_idx, "action_token_begin_idx"),
        ("action chunk size", getattr(processor, "action_chunk_size", None), config.action_chunk_size,
         "action_chunk_size"),
        ("image size", getattr(processor, "image_size", None), int(vision.image_size), "vision_config.image_size"),
        ("<image> tokens per image", getattr(processor, "num_image_tokens", None), _image_tokens(config),
         "(image_size / patch_size)^2"),
        ("camera views", getattr(processor, "num_views", None), getattr(config, "num_views", 1), "num_views"),
        ("robot-state dimension", getattr(processor, "state_dim", None), getattr(config, "state_dim", 0),
         "state_dim"),
    ]  # fmt: skip
    tokenizer = getattr(processor, "tokenizer", None)
    if tokenizer is not None:
        image_id = tokenizer.convert_tokens_to_ids("<image>")
        checks.append(("<image> token id", image_id, config.image_token_index, "image_token_index"))
    problems = [
        f"{what}: processor {mine} vs model {theirs} (config {field})"
        for what, mine, theirs, field in checks
        if mine is not None and int(mine) != int(theirs)
    ]
    vocab = config.text_config.vocab_size
    if tokenizer is not None and len(tokenizer) > vocab:
        problems.append(f"tokenizer size: processor {len(tokenizer)} tokens vs model vocabulary {vocab}")
    if problems:
        raise ValueError(
            "model and processor disagree (they must come from the same checkpoint):\n  - "
            + "\n  - ".join(problems)
        )


def processor_layout(config, processor) -> ActionTokenLayout:
    """``processor.action_token_layout``, checked against the vocabulary and ``config.action_token_layout``
    and the rest of the processor with :func:`check_processor` (``ValueError`` naming both sides)."""
    layout = getattr(processor, "action_token_layout", None)
    if layout is None:
        raise ValueError(
            f"processor {type(processor).__name__} has no action-token layout (no bin_policy / action tokens): "
            "it cannot be used to decode actions"
        )
    layout.check_within(config.text_config.vocab_size, "the model's vocabulary")
    layout.check_matches(
        config.get_action_token_layout(fallback="none"),
        "the processor (bin_policy)",
        "the model (config.action_token_layout)",
        hint="model and processor must come from the same checkpoint",
    )
    check_processor(config, processor)
    return layout


def adopt_processor_layout(config, processor) -> ActionTokenLayout:
    """:func:`processor_layout`, written into ``config`` when it has none (a released ``config.json``), so a
    later ``save_pretrained`` stores it and ``predict_action`` needs no processor for the token ids."""
    layout = processor_layout(config, processor)
    if config.get_action_token_layout(fallback="none") is None:
        config.set_action_token_layout(layout)
    return layout
