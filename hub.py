"""Hub packaging: save a model + processor as a self-contained ``trust_remote_code`` folder.

``save_pretrained`` of the model and the processor already copies the Hub files (the
defining module and, recursively, its relative imports) and writes ``auto_map`` into
``config.json`` / ``processor_config.json``. This module adds the model card and one
call that does all three.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["render_model_card", "save_hub_folder"]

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

SpatialVLA vision-language-action policy (PaliGemma2 backbone, Ego3D position encoding from depth,
adaptive Gaussian action grids: 3 tokens per action step, chunks of {chunk} steps).

| field | value |
|---|---|
| action tokens | {num_action_tokens} (translation {n_trans} / rotation {n_rot} / gripper {n_grip}) |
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
inputs = processor(images=[image], text=["put the red cube on the plate"], unnorm_key={unnorm_key!r})
with torch.no_grad():
    token_ids = model.predict_action(**inputs).action_token_ids
actions = processor.decode_actions(token_ids, unnorm_key={unnorm_key!r})["actions"]  # (1, {chunk}, 7)
```

With an RGB-D camera pass `depth=[depth_m]` (metres, same size as the image) and `intrinsic=[K]`
(3x3 for the original image size) to the processor: the built-in ZoeDepth is then not run.

## Provenance

{provenance}
"""


def render_model_card(
    *,
    title: str,
    repo_id: str,
    num_action_tokens: int,
    slot_sizes: tuple[int, int, int],
    chunk: int,
    attention_mode: str,
    use_vision_zoe: bool,
    unnorm_keys: list[str],
    provenance: str = "Written by `spatialvla`.",
    license: str = "mit",
    extra_tags: list[str] | None = None,
) -> str:
    """The README.md text of a model folder (YAML metadata + a usage snippet that runs as written)."""
    n_trans, n_rot, n_grip = slot_sizes
    tags = "".join(f"- {t}\n" for t in (extra_tags or []))
    depth_source = (
        "built-in ZoeDepth (frozen) or sensor depth"
        if use_vision_zoe
        else "sensor depth only (no depth model)"
    )
    return _CARD_TEMPLATE.format(
        title=title,
        repo_id=repo_id,
        license=license,
        extra_tags=tags,
        chunk=chunk,
        num_action_tokens=num_action_tokens,
        n_trans=n_trans,
        n_rot=n_rot,
        n_grip=n_grip,
        attention_mode=attention_mode,
        depth_source=depth_source,
        unnorm_keys=", ".join(f"`{k}`" for k in unnorm_keys) or "(none)",
        unnorm_key=unnorm_keys[0] if unnorm_keys else None,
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
    _sync_slot_sizes(model.config, processor.action_tokenizer)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    tokenizer = processor.action_tokenizer
    config = model.config
    card = render_model_card(
        title=title,
        repo_id=card_kwargs.pop("repo_id", str(folder)),
        num_action_tokens=tokenizer.vocab_size,
        slot_sizes=tuple(stop - start for start, stop in tokenizer.slot_ranges),
        chunk=processor.action_chunk_size,
        attention_mode=getattr(config, "attention_mode", "causal"),
        use_vision_zoe=bool(getattr(config, "use_vision_zoe", False)),
        unnorm_keys=list(processor.statistics),
        **card_kwargs,
    )
    (folder / "README.md").write_text(card)
    _check_auto_maps(folder)
    return folder


def _sync_slot_sizes(config, action_tokenizer) -> None:
    """Write the processor's slot sizes into the model config (so ``predict_action`` needs no processor);
    raise when the two disagree."""
    sizes = [stop - start for start, stop in action_tokenizer.slot_ranges]
    if sum(sizes) != config.spatial_token_num:
        raise ValueError(
            f"processor grids have {sum(sizes)} action tokens, the model {config.spatial_token_num}"
        )
    current = getattr(config, "action_slot_sizes", None)
    if current is not None and [int(s) for s in current] != sizes:
        raise ValueError(f"model action_slot_sizes {list(current)} differ from the processor grids {sizes}")
    config.action_slot_sizes = sizes


def _check_auto_maps(folder: Path) -> None:
    """Raise if a saved folder would not load through the Auto classes."""
    config = json.loads((folder / "config.json").read_text())
    proc = json.loads((folder / "processor_config.json").read_text())
    missing = [k for k in ("AutoConfig", "AutoModel") if k not in config.get("auto_map", {})]
    if "AutoProcessor" not in proc.get("auto_map", {}):
        missing.append("AutoProcessor")
    if missing:
        raise RuntimeError(f"saved folder {folder} lacks auto_map entries {missing}")
    for name in ("configuration_spatialvla.py", "modeling_spatialvla.py", "processing_spatialvla.py"):
        if not (folder / name).exists():
            raise RuntimeError(f"saved folder {folder} lacks the Hub file {name}")
