"""Hub packaging: save a model + processor as a self-contained ``trust_remote_code`` folder.

``save_pretrained`` of the model and the processor already copies the Hub files (the
defining module and, recursively, its relative imports) and writes ``auto_map`` into
``config.json`` / ``processor_config.json``. This module adds the model card and one
call that does all three.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["HUB_FILES", "render_model_card", "save_hub_folder", "slot_summary"]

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
)

_CARD_TEMPLATE = """---
library_name: transformers
pipeline_tag: robotics
license: {license}
tags:
- robotics
- vision-language-action
- spatialvla
- paligemma2
- ego3d
{extra_tags}---

# {title}

SpatialVLA vision-language-action policy (PaliGemma2 backbone, {ego3d_phrase},
{grid_kind}: {tokens_per_step} tokens per action step, chunks of {chunk} steps).

| field | value |
|---|---|
| action tokens | {slot_summary} |
| action chunk | {chunk} steps x 7 DoF `[dx, dy, dz, droll, dpitch, dyaw, gripper]` |
| attention | {attention_mode} |
| depth | {depth_source} |
| statistics keys (`unnorm_key`) | {unnorm_keys} |

## Usage

```python
import torch
from PIL import Image
from transformers import AutoModel, AutoProcessor

path = "{repo_id}"
processor = AutoProcessor.from_pretrained(path, trust_remote_code=True)
model = AutoModel.from_pretrained(path, trust_remote_code=True).eval()

image = Image.open("scene.png").convert("RGB")
inputs = processor(images=[image], text=["put the red cube on the plate"], unnorm_key={unnorm_key})
with torch.no_grad():
    out = model.predict_action(**inputs, processor=processor, unnorm_key={unnorm_key})
actions = out.actions  # (1, {chunk}, 7) un-normalised; out.action_token_ids: (1, {num_tokens})
```

With an RGB-D camera pass `depth=[depth_m]` (metres, same size as the image) and `intrinsic=[K]`
(3x3 for the original image size) to the processor: the built-in ZoeDepth is then not run.

## transformers conventions and the deviations from them

The model composes transformers' own `SiglipVisionModel`, `Gemma2ForCausalLM` and `ZoeDepthForDepthEstimation`.
Outputs follow the 5.x multimodal convention (`attentions`, `hidden_states`, `image_outputs`, `cache`; flags and
`return_dict` from the keyword or the config) and `get_image_features(pixel_values, intrinsic, depth)` returns a
`BaseModelOutputWithPooling`. Three deliberate deviations, each for the released numerics or files:

- **Action-token rows of `inputs_embeds`** come from the separate `spatial_embed_tokens` table (the text table
  is frozen in pre-training), so build `inputs_embeds` with `model.embed_inputs(input_ids, image_features)`,
  not `model.get_input_embeddings()(input_ids)`. The output head is never tied to the text embedding.
- **Eager attention by default**: Gemma2 softcaps its attention logits and the model passes explicit 4D masks
  (one causal mask for training and inference); SigLIP and ZoeDepth default to eager as well, which
  reproduces the released numbers bit for bit (`attn_implementation={{"vision_config": "sdpa"}}` for speed).
- **Flat weight layout** (`vision_tower.*`, `multi_modal_projector.*`, `language_model.model.*`,
  `language_model.lm_head.*`, `vision_zoe_model.*`, ...) as in the released checkpoints, which therefore load
  unchanged (the 4.47 ZoeDepth names are mapped on load and written back on save).

## Provenance

{provenance}
"""


def slot_summary(layout) -> str:
    """One line describing an ``ActionTokenLayout``: ``"130 (translation 64 / rotation 64 / gripper 2)"``,
    or ``"256 shared by the 7 slots x / y / ... / gripper"`` when every slot uses the same ids."""
    lo, hi = layout.id_span
    if len(set(layout.slot_ranges)) == 1:
        return f"{hi - lo} shared by the {layout.tokens_per_step} slots {' / '.join(layout.slot_names)}"
    slots = " / ".join(f"{n} {size}" for n, size in zip(layout.slot_names, layout.slot_sizes))
    return f"{hi - lo} ({slots})"


def render_model_card(
    *,
    title: str,
    repo_id: str,
    layout,
    chunk: int,
    attention_mode: str,
    use_vision_zoe: bool,
    unnorm_keys: list[str],
    use_ego3d: bool = True,
    ego3d_sampling: tuple[int, int] | None = None,
    provenance: str = "Written by `spatialvla`.",
    license: str = "mit",
    extra_tags: list[str] | None = None,
) -> str:
    """The README.md text of a model folder (YAML metadata + a usage snippet that runs as written).

    ``layout``: the checkpoint's ``ActionTokenLayout`` (tokens per step, slot names and sizes).
    ``ego3d_sampling``: ``(ego3d_patch_reso, patch_size)``, named in the depth row when given."""
    shared = len(set(layout.slot_ranges)) == 1
    tags = "".join(f"- {t}\n" for t in (extra_tags or []))
    if not use_ego3d:
        depth_source = "not used: no Ego3D position encoding (the ablation variant)"
    elif use_vision_zoe:
        depth_source = "built-in ZoeDepth (frozen) or sensor depth"
    else:
        depth_source = "sensor depth only (no depth model)"
    if use_ego3d and ego3d_sampling is not None:
        reso, patch = ego3d_sampling
        depth_source += (
            f"; Ego3D back-projects {reso} x {reso} block-mean depths per {patch} px patch "
            f"({patch // reso} px blocks)"
        )
    return _CARD_TEMPLATE.format(
        title=title,
        repo_id=repo_id,
        license=license,
        extra_tags=tags,
        chunk=chunk,
        grid_kind="linear per-dimension action bins" if shared else "adaptive Gaussian action grids",
        tokens_per_step=layout.tokens_per_step,
        slot_summary=slot_summary(layout),
        num_tokens=layout.tokens_per_step * chunk,
        attention_mode=attention_mode,
        depth_source=depth_source,
        ego3d_phrase="Ego3D position encoding from depth"
        if use_ego3d
        else "without the Ego3D position encoding",
        unnorm_keys=", ".join(f"`{k}`" for k in unnorm_keys) or "(none)",
        unnorm_key=json.dumps(unnorm_keys[0]) if unnorm_keys else None,  # a double-quoted Python string
        provenance=provenance,
    )


def save_hub_folder(
    model, processor, folder: str | Path, *, title: str = "SpatialVLA", **card_kwargs
) -> Path:
    """Save ``model`` and ``processor`` into ``folder`` with the Hub files and a model card.

    Returns the folder. The folder loads with ``AutoModel`` / ``AutoProcessor.from_pretrained(folder,
    trust_remote_code=True)`` in a Python process where ``spatialvla`` is not importable.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    layout = _sync_token_layout(model, processor)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    config = model.config
    card = render_model_card(
        title=title,
        repo_id=card_kwargs.pop("repo_id", str(folder)),
        layout=layout,
        chunk=processor.action_chunk_size,
        attention_mode=getattr(config, "attention_mode", "causal"),
        use_vision_zoe=bool(getattr(config, "use_vision_zoe", False)),
        use_ego3d=bool(getattr(config, "use_ego3d", True)),
        ego3d_sampling=(int(config.ego3d_patch_reso), int(config.vision_config.patch_size)),
        unnorm_keys=list(processor.statistics),
        **card_kwargs,
    )
    (folder / "README.md").write_text(card)
    _check_auto_maps(folder)
    return folder


def _sync_token_layout(model, processor):
    """The processor's ``ActionTokenLayout``, written into the model config (so the saved ``config.json``
    carries it and ``predict_action`` needs no processor); ``ValueError`` naming both when they disagree."""
    layout = processor.action_token_layout
    if layout is None:
        raise ValueError("the processor has no bin_policy / action tokens: nothing to decode actions with")
    model.attach_processor(processor)  # checks against config.action_token_layout, fills it when missing
    return layout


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
