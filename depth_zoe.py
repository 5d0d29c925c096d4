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

import math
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


def zoedepth_domain_logits(zoe_model, head_inputs: dict) -> torch.Tensor:
    """Per-image NYU/KITTI logits ``(B, n_domains)`` from the multi-head's own classifier modules."""
    head = zoe_model.metric_head
    bottleneck = head.conv2(head_inputs["bottleneck"])
    return head.mlp_classifier(head.patch_transformer(bottleneck)[:, 0, :])


def _select(t: torch.Tensor, index: torch.Tensor | None) -> torch.Tensor:
    return t if index is None else t[index]


#: ``inv_attractor``'s constants as the library's unnormed attractor calls it (its defaults)
_ATTRACTOR_ALPHA, _ATTRACTOR_GAMMA = 300, 2
#: elements of one ``(n, bins, rows, W)`` tile of the attractor loop and of the bin expectation (1 MiB of
#: float32: its few temporaries stay in cache; 2-4x fewer small ops than 256 KiB tiles, measured fastest
#: at 1 and 2 threads on the mid configuration's 192 x 192 and 384 x 384 maps)
_TILE_ELEMENTS = 1 << 18
#: elements per image and bin a softmax tile holds a multiple of (4 AVX-512 vectors of float32)
_SOFTMAX_ALIGN = 64


def _attractor(attractor, x, prev_bin, prev_bin_embedding) -> tuple[torch.Tensor, torch.Tensor]:
    """``attractor(x, prev_bin, prev_bin_embedding, interpolate=True)``: the next ``prev_bin`` and the bin
    centres, ``(n, bins, H, W)`` each (the same tensor for the unnormed attractor).

    For the library's memory-efficient unnormed attractor (the released two-head model's) its operations,
    with the loop over the attractor points run tile by tile over image rows so the ``(n, bins, rows, W)``
    intermediates stay in cache; the loop is exact elementwise arithmetic (subtract, square, multiply, add,
    divide), so the result is bit-identical to the library's, only faster. Any other attractor: the
    library's module.
    """
    if type(attractor).__name__ != "ZoeDepthAttractorLayerUnnormed" or not attractor.memory_efficient:
        return attractor(x, prev_bin, prev_bin_embedding, interpolate=True)
    x = x + F.interpolate(prev_bin_embedding, x.shape[-2:], mode="bilinear", align_corners=True)
    points = attractor.act2(attractor.conv2(attractor.act1(attractor.conv1(x))))
    height, width = points.shape[-2:]
    bin_centers = F.interpolate(prev_bin, (height, width), mode="bilinear", align_corners=True)
    out = torch.empty_like(bin_centers)
    rows = _tile_rows(bin_centers.shape)
    for r0 in range(0, height, rows):
        centers, tile_points = bin_centers[:, :, r0 : r0 + rows], points[:, :, r0 : r0 + rows]
        delta = torch.zeros_like(centers)
        for i in range(attractor.n_attractors):
            dx = tile_points[:, i : i + 1] - centers
            delta.add_(dx.div_(dx.pow(_ATTRACTOR_GAMMA).mul_(_ATTRACTOR_ALPHA).add_(1)))
        if attractor.kind == "mean":
            delta = delta / attractor.n_attractors
        torch.add(centers, delta, out=out[:, :, r0 : r0 + rows])
    return out, out


def _tile_rows(shape: torch.Size, align: int = 1) -> int:
    """Image rows per tile of an ``(n, bins, H, W)`` tensor so a tile holds about :data:`_TILE_ELEMENTS`,
    a multiple of ``align`` elements per image and bin where ``align`` > 1."""
    n, bins, _, width = shape
    rows = max(1, _TILE_ELEMENTS // (n * bins * width))
    step = align // math.gcd(width, align)
    return max(step, rows // step * step)


def _expected_depth(module, main_feature, condition_feature, bin_centers) -> torch.Tensor:
    """``sum(module(main_feature, condition_feature) * bin_centers, dim=1, keepdim=True)``: the expected
    depth ``(n, 1, H, W)`` under the per-pixel bin probabilities of the library's
    ``ZoeDepthConditionalLogBinomialSoftmax``, with ``bin_centers`` ``(n, bins, H, W)``.

    The per-pixel quantities (probability, temperature and their logarithms, ``(n, 1, H, W)``) are computed
    once, as the library does; the ``(n, bins, H, W)`` part (log-binomial, softmax over the bins, the
    weighted sum) runs tile by tile over image rows, so its temporaries stay in cache instead of making
    eight passes over a 38 MB tensor per image. Each element sees the library's operations in its order
    (the softmax and the sum reduce over the bins only) and tiles hold whole blocks of
    :data:`_SOFTMAX_ALIGN` pixels, so the result is bit-identical, 2.5-4x faster at 384 x 384 x 64 bins.
    Any other module: the module, then the sum.
    """
    transform = getattr(module, "log_binomial_transform", None)
    library_softmax = (
        type(module).__name__ == "ZoeDepthConditionalLogBinomialSoftmax"
        and transform is not None
        and getattr(transform, "act", None) is torch.softmax
    )
    if not library_softmax:
        return torch.sum(module(main_feature, condition_feature) * bin_centers, dim=1, keepdim=True)
    out = module.mlp(torch.concat((main_feature, condition_feature), dim=1))
    probabilities, temperature = out[:, :2, ...], out[:, 2:, ...]
    probabilities = probabilities + module.p_eps
    probabilities = probabilities[:, 0, ...] / (probabilities[:, 0, ...] + probabilities[:, 1, ...])
    temperature = temperature + module.p_eps
    temperature = temperature[:, 0, ...] / (temperature[:, 0, ...] + temperature[:, 1, ...])
    temperature = temperature.unsqueeze(1)
    temperature = (module.max_temp - module.min_temp) * temperature + module.min_temp
    # LogBinomialSoftmax.forward (eps 1e-4): y = log_binom(k - 1, k) + k log p + (k - 1 - k) log(1 - p)
    probabilities = probabilities.unsqueeze(1)
    log_one_minus = torch.log((1 - probabilities).clamp(min=1e-4, max=1.0))
    log_p = torch.log(probabilities.clamp(min=1e-4, max=1.0))
    k, k_minus_1 = transform.k_idx, transform.k_minus_1
    log_binom, k_rest = _log_binom(k_minus_1, k), k_minus_1 - k
    depth = bin_centers.new_empty((bin_centers.shape[0], 1, *bin_centers.shape[-2:]))
    # whole vector blocks per tile: torch's softmax takes another exp for a block's leftover elements, so a
    # tile boundary inside a block would round those elements differently from the untiled library call
    rows = _tile_rows(bin_centers.shape, align=_SOFTMAX_ALIGN)
    for r0 in range(0, bin_centers.shape[-2], rows):
        tile = slice(r0, r0 + rows)
        y = k * log_p[:, :, tile]
        y.add_(log_binom)  # addition commutes exactly: the library's sum in another order, same numbers
        y.add_(k_rest * log_one_minus[:, :, tile])
        probs = torch.softmax(y.div_(temperature[:, :, tile]), dim=1)
        torch.sum(probs.mul_(bin_centers[:, :, tile]), dim=1, keepdim=True, out=depth[:, :, tile])
    return depth


def _log_binom(n: torch.Tensor, k: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """log(n choose k) by Stirling's approximation (the library's ``log_binom``)."""
    n = n + eps
    k = k + eps
    return n * torch.log(n) - k * torch.log(k) - (n - k) * torch.log(n - k + eps)


def _one_head(head, conf: dict, x, bin_embeddings, last, index: torch.Tensor | None) -> torch.Tensor:
    """The library's head-specific part (seed bins, attractors, conditional log-binomial) of bin
    configuration ``conf`` for the images ``index`` (None = all), on inputs already computed once for the
    batch: ``x = conv2(bottleneck)``, the seed and per-block bin embeddings, ``outconv_activation``.
    The library's operations in its order, so the same numbers as its forward on these images.
    Returns ``(n, 1, 384, 384)`` metres."""
    name, min_depth, max_depth = conf["name"], conf["min_depth"], conf["max_depth"]
    _, seed_bin_centers = head.seed_bin_regressors[name](_select(x, index))
    if head.bin_centers_type in ["normed", "hybrid2"]:
        prev_bin = (seed_bin_centers - min_depth) / (max_depth - min_depth)
    else:
        prev_bin = seed_bin_centers
    prev_bin_embedding = _select(bin_embeddings[0], index)
    for attractor, bin_embedding in zip(head.attractors[name], bin_embeddings[1:]):
        bin_embedding = _select(bin_embedding, index)
        prev_bin, bin_centers = _attractor(attractor, bin_embedding, prev_bin, prev_bin_embedding)
        prev_bin_embedding = bin_embedding
    last = _select(last, index)
    bin_centers = F.interpolate(bin_centers, last.shape[-2:], mode="bilinear", align_corners=True)
    bin_embedding = F.interpolate(prev_bin_embedding, last.shape[-2:], mode="bilinear", align_corners=True)
    return _expected_depth(head.conditional_log_binomial[name], last, bin_embedding, bin_centers)


def _metric_depth_grouped(zoe_model, head_inputs: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Metric head for a batch with every image on its own head, and the per-image domain logits.

    One pass: the parts every head shares (bottleneck conv, the domain classifier, the seed and block
    projectors) run once for the batch, then each head's own part (seed regressor, attractors,
    conditional log-binomial) once for the images whose own vote chose it, so the cost is that of one
    batched pass whatever the votes. Each image gets the head the library would pick for it alone
    (argmax of the softmax of its own logits), and the library's operations in its order: for a batch
    whose images all agree, exactly the library's ``metric_head`` output. One host read per batch (the
    chosen heads: a Python-level module choice, as in the library's own head).
    """
    head = zoe_model.metric_head
    configurations = getattr(zoe_model.config, "bin_configurations", [])
    if len(configurations) <= 1:
        return head(**head_inputs)[0], None
    x = head.conv2(head_inputs["bottleneck"])
    logits = head.mlp_classifier(head.patch_transformer(x)[:, 0, :])
    own_choice = torch.argmax(torch.softmax(logits, dim=-1), dim=-1)
    bin_embeddings = [head.seed_projector(x)] + [
        projector(feature) for projector, feature in zip(head.projectors, head_inputs["feature_blocks"])
    ]
    last = head_inputs["outconv_activation"]
    choices = own_choice.tolist()  # the one host read
    if len(set(choices)) == 1:
        return _one_head(head, head.bin_configurations[choices[0]], x, bin_embeddings, last, None), logits
    depth = last.new_empty((last.shape[0], 1, *last.shape[-2:]))
    for domain in sorted(set(choices)):
        index = (own_choice == domain).nonzero().flatten()
        depth[index] = _one_head(head, head.bin_configurations[domain], x, bin_embeddings, last, index)
    return depth, logits


def _predict_per_image_heads(
    zoe_model, x: torch.Tensor, batch_invariant: bool = True
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Predicted depth ``(B, 384, 384)`` with each image's own head, and its domain logits.

    The backbone (about 60% of the released model's time) always runs once for the batch.
    ``batch_invariant=True`` (default) then runs the neck and heads image by image: torch's CPU
    convolutions in the neck round differently for different batch sizes (~5e-6 relative), so this is
    what makes an image's depth bit-identical alone or in any batch, and on CPU it is also the faster
    one (the head's ``(n, 64, 384, 384)`` elementwise work stays in cache; ``bench/bench_ego3d.py``).
    ``False`` runs them batched, every head once for its images (:func:`_metric_depth_grouped`: one
    batched pass; faster on GPUs; equal up to that rounding).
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
