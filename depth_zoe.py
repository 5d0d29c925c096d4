"""ZoeDepth pipeline of SpatialVLA: the released pre/post-processing around transformers'
``ZoeDepthForDepthEstimation`` with the NYU/KITTI head chosen per image, and the 4.47 -> 5.x weight names.

The model holds the library's ``ZoeDepthForDepthEstimation`` as ``vision_zoe_model`` (built from
``config.vision_zoe_config``; the 4.47 BEiT weight names of a released checkpoint are renamed by the
library's own ``BeitBackbone`` conversion mapping, :data:`ZOEDEPTH_KEY_MAPPING` is the same renaming for a
standalone ``from_pretrained(key_mapping=...)``) and calls :func:`estimate_depth`. That is the one loading
path: there is no separate depth wrapper.

Units and shapes: images ``(B, 3, H, W)`` RGB in [0, 1]; depth ``(B, 1, H, W)`` float32 metres at the
input size; the raw prediction ``(B, 384, 384)`` metres. Released processing (DESIGN.md section 3): reflect-pad
31 px, bicubic (align_corners) to 384 x 384, normalise mean = std = 0.5, predict, bicubic back to
``(H + 62) x (W + 62)``, crop 31 px per side. The library sums the domain (NYU / KITTI) logits over the
batch, which lets one image's depth depend on the others; :func:`estimate_depth` gives every image its
own head.

This file is a ``trust_remote_code`` Hub file: it imports only torch.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = [
    "ZOEDEPTH_KEY_MAPPING",
    "estimate_depth",
    "predict_zoedepth_raw",
    "zoedepth_domain_logits",
    "zoedepth_postprocess",
    "zoedepth_preprocess",
]

# Released ZoeDepth pre/post-processing (DESIGN.md section 3).
ZOE_PAD_PX = 31
ZOE_INPUT_HW = (384, 384)
ZOE_MEAN = 0.5
ZOE_STD = 0.5

# transformers 4.47 BEiT backbone names -> transformers 5 names (regex -> replacement, applied in order).
# Patterns are not anchored, so they work on keys with any prefix (``vision_zoe_model.``) and leave
# already-converted keys unchanged.
_LAYER = r"(backbone\.beit\.layers\.\d+\.)"
ZOEDEPTH_KEY_MAPPING: dict[str, str] = {
    r"backbone\.embeddings\.": "backbone.beit.embeddings.",
    r"backbone\.encoder\.layer\.(\d+)\.": r"backbone.beit.layers.\1.",
    _LAYER + r"attention\.attention\.relative_position_bias\.": r"\1relative_position_bias.",
    _LAYER + r"attention\.attention\.query\.": r"\1attention.q_proj.",
    _LAYER + r"attention\.attention\.key\.": r"\1attention.k_proj.",
    _LAYER + r"attention\.attention\.value\.": r"\1attention.v_proj.",
    _LAYER + r"attention\.output\.dense\.": r"\1attention.o_proj.",
    _LAYER + r"intermediate\.dense\.": r"\1mlp.fc1.",
    _LAYER + r"output\.dense\.": r"\1mlp.fc2.",
}


def zoedepth_preprocess(pixel_values_01: torch.Tensor) -> torch.Tensor:
    """Released ZoeDepth input: reflect-pad 31 px, bicubic (align_corners) to 384 x 384, (x - 0.5) / 0.5.

    ``(B, 3, H, W)`` in [0, 1] -> float32 ``(B, 3, 384, 384)``.
    """
    if pixel_values_01.ndim != 4 or pixel_values_01.shape[1] != 3:
        raise ValueError(f"pixel_values_01 must have shape (B, 3, H, W); got {tuple(pixel_values_01.shape)}")
    x = F.pad(pixel_values_01.to(torch.float32), (ZOE_PAD_PX,) * 4, mode="reflect")
    x = F.interpolate(x, size=ZOE_INPUT_HW, mode="bicubic", align_corners=True)
    return (x - ZOE_MEAN) / ZOE_STD


def zoedepth_postprocess(predicted_depth: torch.Tensor, out_hw: Sequence[int] = (224, 224)) -> torch.Tensor:
    """Released ZoeDepth output: bicubic (align_corners) to (H + 62) x (W + 62), crop 31 px per side.

    ``(B, 384, 384)`` metres -> float32 ``(B, 1, H, W)`` for ``out_hw = (H, W)`` (the input size).
    """
    h, w = out_hw
    d = F.interpolate(
        predicted_depth.to(torch.float32)[:, None],
        size=(h + 2 * ZOE_PAD_PX, w + 2 * ZOE_PAD_PX),
        mode="bicubic",
        align_corners=True,
    )
    return d[..., ZOE_PAD_PX : ZOE_PAD_PX + h, ZOE_PAD_PX : ZOE_PAD_PX + w]


def _zoedepth_feature_maps(zoe_model, x: torch.Tensor) -> list[torch.Tensor]:
    """BEiT backbone feature maps for the batch (batch-size invariant on CPU: measured bit-identical)."""
    return list(zoe_model.backbone(pixel_values=x).feature_maps)


def _zoedepth_head_inputs(zoe_model, feature_maps: list[torch.Tensor], hw: tuple[int, int]) -> dict:
    """Neck + relative head (the library's forward through its public modules) -> metric-head inputs."""
    patch_h, patch_w = hw[0] // zoe_model.patch_size, hw[1] // zoe_model.patch_size
    hidden_states, features = zoe_model.neck(feature_maps, patch_h, patch_w)
    relative_depth, outconv = zoe_model.relative_head(hidden_states)
    return {
        "outconv_activation": outconv,
        "bottleneck": features,
        "feature_blocks": hidden_states,
        "relative_depth": relative_depth,
    }


def _head_inputs_subset(head_inputs: dict, index: torch.Tensor) -> dict:
    return {k: ([t[index] for t in v] if isinstance(v, list) else v[index]) for k, v in head_inputs.items()}


def _domain_choice(domain_logits: torch.Tensor) -> torch.Tensor:
    """The head index the library picks for a batch of these logits: argmax of softmax of their sum."""
    return torch.argmax(torch.softmax(domain_logits.sum(dim=0, keepdim=True), dim=-1), dim=-1)[0]


def zoedepth_domain_logits(zoe_model, head_inputs: dict) -> torch.Tensor:
    """Per-image NYU/KITTI logits ``(B, n_domains)`` from the multi-head's own classifier modules."""
    head = zoe_model.metric_head
    bottleneck = head.conv2(head_inputs["bottleneck"])
    return head.mlp_classifier(head.patch_transformer(bottleneck)[:, 0, :])


def _metric_depth_grouped(zoe_model, head_inputs: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Metric head for a batch with every image on its own head, and the per-image domain logits.

    The library's multi-head runs one head for the whole batch (the argmax of its summed vote) and returns
    each image's own logits. One run therefore suffices whenever every image's own vote agrees with the
    summed one (always for a single image); only the images that disagree run again, grouped by their own
    head (a group whose summed vote still disagrees, by a few ulps, runs image by image). The classifier is
    never run outside the library's head.
    """
    depth, logits = zoe_model.metric_head(**head_inputs)
    if len(getattr(zoe_model.config, "bin_configurations", [])) <= 1:
        return depth, None
    own_choice = torch.argmax(torch.softmax(logits, dim=-1), dim=-1)
    disagree = torch.nonzero(own_choice != _domain_choice(logits)).flatten()
    if disagree.numel() == 0:
        return depth, logits
    depth = depth.clone()
    for domain in torch.unique(own_choice[disagree]).tolist():
        index = disagree[own_choice[disagree] == domain]
        groups = [index] if int(_domain_choice(logits[index])) == domain else list(index[:, None])
        for group in groups:
            depth[group] = zoe_model.metric_head(**_head_inputs_subset(head_inputs, group))[0]
    return depth, logits


def _predict_per_image_heads(
    zoe_model, x: torch.Tensor, batch_invariant: bool = True
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Predicted depth ``(B, 384, 384)`` with each image's own head, and its domain logits.

    The backbone (about 60% of the released model's time) always runs once for the batch.
    ``batch_invariant=True`` (default) then runs the neck and heads image by image: torch's CPU
    convolutions in the neck round differently for different batch sizes (~5e-6 relative), so this is
    what makes an image's depth bit-identical alone or in any batch. ``False`` runs them batched, with
    the metric head once per head group (faster on GPUs; equal up to that rounding).
    """
    feature_maps = _zoedepth_feature_maps(zoe_model, x)
    hw = tuple(x.shape[-2:])
    if not batch_invariant:
        depth, logits = _metric_depth_grouped(zoe_model, _zoedepth_head_inputs(zoe_model, feature_maps, hw))
        return depth[:, 0], logits
    per_image = [
        _metric_depth_grouped(
            zoe_model, _zoedepth_head_inputs(zoe_model, [f[i : i + 1] for f in feature_maps], hw)
        )
        for i in range(x.shape[0])
    ]
    depth = torch.cat([d for d, _ in per_image])[:, 0]
    logits = None if per_image[0][1] is None else torch.cat([lg for _, lg in per_image])
    return depth, logits


@torch.no_grad()
def estimate_depth(
    zoe_model, pixel_values_01: torch.Tensor, return_domain_logits: bool = False, batch_invariant: bool = True
):
    """Metric depth from a frozen ``ZoeDepthForDepthEstimation``, every image independent of the others.

    Args:
        zoe_model: transformers ``ZoeDepthForDepthEstimation`` (any dtype/device).
        pixel_values_01: ``(B, 3, H, W)`` RGB in [0, 1] (the model input, not mean/std normalised).
        batch_invariant: bit-identical per-image results whatever the batch (see
            ``_predict_per_image_heads``); the NYU/KITTI head is chosen per image either way.

    Returns:
        ``depth_m`` float32 ``(B, 1, H, W)`` metres (and the ``(B, 2)`` domain logits, or None for a
        single-head model, when ``return_domain_logits``). The raw 384 x 384 prediction is
        :func:`predict_zoedepth_raw`.
    """
    raw, logits = predict_zoedepth_raw(
        zoe_model, pixel_values_01, return_domain_logits=True, batch_invariant=batch_invariant
    )
    depth_m = zoedepth_postprocess(raw, pixel_values_01.shape[-2:])
    return (depth_m, logits) if return_domain_logits else depth_m


@torch.no_grad()
def predict_zoedepth_raw(
    zoe_model, pixel_values_01: torch.Tensor, return_domain_logits: bool = False, batch_invariant: bool = True
):
    """ZoeDepth's float32 ``(B, 384, 384)`` prediction (metres) on the released preprocessing, per-image heads."""
    param = next(zoe_model.parameters())
    x = zoedepth_preprocess(pixel_values_01.to(param.device)).to(param.dtype)
    raw, logits = _predict_per_image_heads(zoe_model, x, batch_invariant=batch_invariant)
    raw = raw.to(torch.float32)
    return (raw, logits) if return_domain_logits else raw
