"""Ego3D position encoding: depth -> egocentric points -> sinusoidal features -> MLP.

Frames and units
----------------
* ``depth_m``: metric depth along the optical axis, metres, shape ``(B, 1, H, W)``.
* ``K``: pinhole intrinsics **for that H x W image** (pixels), ``(3, 3)`` or ``(B, 3, 3)``.
  Continuous pixel coordinates: pixel ``(row i, col j)`` covers ``[j, j+1) x [i, i+1)``, its centre is
  ``(j + 0.5, i + 0.5)``. Under this convention a resize scales ``fx, cx`` by ``W_out / W_in`` and
  ``fy, cy`` by ``H_out / H_in`` (the released processor rule, :func:`scale_intrinsics`).
* ``points_cam``: camera frame (x right, y down, z forward), metres.

The back-projection, normalisation and frequency encoding always run in float32 (bf16 would round pixel
centres above 128 and the entries of K); only the MLP runs in the module's dtype.

ZoeDepth: :func:`estimate_depth` reproduces the released pre/post-processing around transformers'
``ZoeDepthForDepthEstimation`` but chooses the NYU/KITTI head per image (the library sums the domain
logits over the batch, which lets one image's depth depend on the others).

This file is a ``trust_remote_code`` Hub file: it imports only the standard library, numpy, torch and
transformers' public API.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "EGO3D_NORM_CENTER_M",
    "EGO3D_NORM_SCALE_M",
    "ZOEDEPTH_KEY_MAPPING",
    "Ego3DPositionEncoding",
    "ZoeDepthEstimator",
    "backproject_patches",
    "convert_zoedepth_key",
    "convert_zoedepth_state_dict",
    "crop_intrinsics",
    "estimate_depth",
    "frequency_encoding",
    "plot_depth_and_points",
    "predict_zoedepth_raw",
    "random_resized_crop_intrinsics",
    "scale_intrinsics",
    "sub_patch_centers",
    "validate_intrinsics",
    "zoedepth_config_from_dict",
    "zoedepth_domain_logits",
    "zoedepth_postprocess",
    "zoedepth_preprocess",
]

# Normalisation of camera-frame points: c_n = (c - centre) / scale, so x, y in [-2, 2] m and z in
# [0, 4] m map to [-1, 1] (released model).
EGO3D_NORM_CENTER_M = (0.0, 0.0, 2.0)
EGO3D_NORM_SCALE_M = 2.0
# Depth used for a sub-patch when its whole image has no valid depth pixel: the z of the normalisation
# centre, i.e. the encoding's neutral value.
EMPTY_IMAGE_FILL_DEPTH_M = EGO3D_NORM_CENTER_M[2]

# Released ZoeDepth pre/post-processing (SPEC section 3).
ZOE_PAD_PX = 31
ZOE_INPUT_HW = (384, 384)
ZOE_MEAN = 0.5
ZOE_STD = 0.5


# ----------------------------------------------------------------------------------------------------
# Intrinsics helpers (numpy or torch in, same type out)
# ----------------------------------------------------------------------------------------------------


def _is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def _float_copy(K):
    """A float copy of K (torch keeps dtype/device if floating, numpy -> float64 unless float32)."""
    if _is_torch(K):
        return K.clone() if K.is_floating_point() else K.to(torch.float32)
    K = np.asarray(K)
    return K.astype(K.dtype if K.dtype in (np.float32, np.float64) else np.float64, copy=True)


def _to_numpy64(K) -> np.ndarray:
    if _is_torch(K):
        return K.detach().to("cpu", torch.float64).numpy()
    return np.asarray(K, dtype=np.float64)


def validate_intrinsics(K, height=None, width=None, name: str = "intrinsics K"):
    """Check pinhole intrinsics; return K unchanged.

    K: ``(3, 3)`` or ``(B, 3, 3)``, numpy or torch, pixels. Raises ``ValueError`` naming the problem (and
    the batch indices) when K has another shape, a non-numeric or non-finite entry, ``fx <= 0`` or
    ``fy <= 0``, ``K[1, 0] != 0`` (a pinhole K is upper triangular; this also rules out a singular K), or
    a bottom row other than ``[0, 0, 1]``. Warns (``UserWarning``) when ``height``/``width`` (numbers, or
    one per matrix of a batch) are given and the principal point lies outside ``[0, width] x [0, height]``.
    ``name`` is how the messages call K (e.g. the argument name).
    """
    try:
        K_np = _to_numpy64(K)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{name} must be a numeric (3, 3) or (B, 3, 3) array, got {type(K).__name__}"
        ) from err
    if K_np.ndim not in (2, 3) or K_np.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (B, 3, 3); got {tuple(K_np.shape)}")
    K_b = K_np.reshape(-1, 3, 3)

    def _where(bad: np.ndarray) -> str:
        return f" (batch indices {np.flatnonzero(bad).tolist()})" if K_np.ndim == 3 else ""

    bad = ~np.isfinite(K_b).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{name} has non-finite entries{_where(bad)}: {K_b[bad][0].tolist()}")
    for label, vals in (("fx = K[0, 0]", K_b[:, 0, 0]), ("fy = K[1, 1]", K_b[:, 1, 1])):
        if (vals <= 0).any():
            raise ValueError(
                f"{name}: {label} must be > 0 (focal length in pixels); got {vals[vals <= 0].tolist()}"
                f"{_where(vals <= 0)}"
            )
    lower = np.abs(K_b[:, 1, 0]) > 1e-6 * np.maximum(np.abs(K_b[:, 1, 1]), 1.0)
    if lower.any():
        raise ValueError(
            f"{name}: K[1, 0] must be 0 (pinhole K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]); got "
            f"{K_b[lower][:, 1, 0].tolist()}{_where(lower)}"
        )
    bottom_ok = np.abs(K_b[:, 2, :] - np.array([0.0, 0.0, 1.0])).max(axis=1) <= 1e-6
    if not bottom_ok.all():
        raise ValueError(
            f"{name}: bottom row must be [0, 0, 1]; got {K_b[~bottom_ok][:, 2, :].tolist()}{_where(~bottom_ok)}"
        )
    cx, cy = K_b[:, 0, 2], K_b[:, 1, 2]
    outside = np.zeros(len(K_b), dtype=bool)
    if width is not None:
        outside |= (cx < 0) | (cx > np.asarray(width, dtype=np.float64))
    if height is not None:
        outside |= (cy < 0) | (cy > np.asarray(height, dtype=np.float64))
    if outside.any():
        hw = np.broadcast_to(
            np.stack(
                np.broadcast_arrays(np.asarray(height, dtype=object), np.asarray(width, dtype=object)), -1
            ),
            (len(K_b), 2),
        )
        sizes = [f"{h} x {w}" for h, w in hw[outside].tolist()]
        warnings.warn(
            f"{name}: principal point (cx, cy) = {np.stack([cx, cy], -1)[outside].tolist()} lies outside the "
            f"image (height x width {sorted(set(sizes))}){_where(outside)}: are these intrinsics for "
            "another resolution?",
            UserWarning,
            stacklevel=2,
        )
    return K


def scale_intrinsics(K, from_hw: Sequence, to_hw: Sequence):
    """Intrinsics after resizing an image from ``from_hw = (H, W)`` to ``to_hw``.

    Row 0 (fx, skew, cx) is scaled by ``W_to / W_from`` and row 1 (fy, cy) by ``H_to / H_from``: the
    released processor's rule, exact for the continuous pixel convention of this module.
    K: ``(..., 3, 3)`` numpy or torch; each size is a number or a ``(B,)`` array (one size per image of a
    ``(B, 3, 3)`` batch). The factors are rounded to K's dtype before the product (float32 K: the
    released processor's float32 values bit for bit). Returns a new array of the same kind.
    """
    (h0, w0), (h1, w1) = from_hw, to_hw
    try:
        sizes = [np.asarray(v, dtype=np.float64) for v in (h0, w0, h1, w1)]
    except (TypeError, ValueError) as err:
        raise TypeError(f"image sizes must be numbers; got from_hw={from_hw}, to_hw={to_hw}") from err
    if any(v.size == 0 or not (np.isfinite(v).all() and (v > 0).all()) for v in sizes):
        raise ValueError(f"image sizes must be finite and positive; got from_hw={from_hw}, to_hw={to_hw}")
    K_out = _float_copy(K)
    for row, factor in ((0, sizes[3] / sizes[1]), (1, sizes[2] / sizes[0])):
        if _is_torch(K_out):
            factor = torch.as_tensor(factor, dtype=K_out.dtype, device=K_out.device)
        else:
            factor = factor.astype(K_out.dtype)
        K_out[..., row, :] *= factor[..., None]
    return K_out


def crop_intrinsics(K, top: float, left: float):
    """Intrinsics after cropping an image at row ``top`` / column ``left`` (pixels): cx -= left, cy -= top."""
    if not all(np.isfinite(np.asarray(v, dtype=np.float64)).all() for v in (top, left)):
        raise ValueError(f"crop offsets must be finite; got top={top}, left={left}")
    K_out = _float_copy(K)
    K_out[..., 0, :] -= left * K_out[..., 2, :]
    K_out[..., 1, :] -= top * K_out[..., 2, :]
    return K_out


def random_resized_crop_intrinsics(K, crop_box: Sequence[float], out_hw: Sequence[float]):
    """Intrinsics after a (random-)resized crop.

    ``crop_box = (top, left, height, width)`` in pixels of the input image (torchvision's
    ``RandomResizedCrop.get_params`` order ``i, j, h, w``); the crop is then resized to ``out_hw``.
    """
    top, left, h, w = crop_box
    return scale_intrinsics(crop_intrinsics(K, top, left), (h, w), out_hw)


# ----------------------------------------------------------------------------------------------------
# Back-projection
# ----------------------------------------------------------------------------------------------------


def _check_depth_shape(depth_m: torch.Tensor, patch_size: int, reso: int) -> tuple[int, int, int]:
    if not isinstance(depth_m, torch.Tensor):
        raise TypeError(
            f"depth_m must be a torch.Tensor (B, 1, H, W) in metres; got {type(depth_m).__name__}"
        )
    if depth_m.ndim != 4 or depth_m.shape[1] != 1:
        raise ValueError(f"depth_m must have shape (B, 1, H, W); got {tuple(depth_m.shape)}")
    if patch_size <= 0 or reso <= 0 or patch_size % reso:
        raise ValueError(f"patch_size ({patch_size}) must be a positive multiple of reso ({reso})")
    b, _, h, w = depth_m.shape
    if h % patch_size or w % patch_size or h == 0 or w == 0:
        raise ValueError(
            f"depth_m height and width must be positive multiples of patch_size={patch_size}; "
            f"got H x W = {h} x {w} (e.g. 224 x 224 for 16 x 16 patches of 14 px)"
        )
    return b, h, w


def _broadcast_K(K, batch: int, device) -> torch.Tensor:
    """K as float32 (B, 3, 3) on ``device``."""
    K_t = torch.as_tensor(K) if not _is_torch(K) else K
    K_t = K_t.to(device=device, dtype=torch.float32)
    if K_t.shape == (3, 3):
        K_t = K_t.expand(batch, 3, 3)
    if K_t.shape != (batch, 3, 3):
        raise ValueError(f"K must have shape (3, 3) or (B, 3, 3) with B = {batch}; got {tuple(K_t.shape)}")
    return K_t


def sub_patch_centers(
    height: int, width: int, block_px: int, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Float32 pixel centres of the ``block_px`` x ``block_px`` blocks: u (W/block,), v (H/block,).

    For 224 px and 7 px blocks: 3.5, 10.5, ..., 220.5.
    """
    u = (torch.arange(width // block_px, device=device, dtype=torch.float32) + 0.5) * block_px
    v = (torch.arange(height // block_px, device=device, dtype=torch.float32) + 0.5) * block_px
    return u, v


_warned_empty_images = False


def _block_mean_depth(depth_m: torch.Tensor, block_px: int, max_depth_m: float | None) -> torch.Tensor:
    """Mean of the valid pixels in each ``block_px`` block -> (B, H/block, W/block), float32, no NaN.

    Valid: finite, > 0 and (if ``max_depth_m``) <= max_depth_m. A block without a valid pixel gets the
    mean valid depth of its image; an image without any valid pixel gets ``EMPTY_IMAGE_FILL_DEPTH_M``
    (with a one-time warning).
    """
    global _warned_empty_images
    d = depth_m[:, 0].to(torch.float32)
    b, h, w = d.shape
    # Comparisons are False for NaN, so these two exclude NaN, +-inf, <= 0 and > max_depth_m.
    upper_ok = d < float("inf") if max_depth_m is None else d <= max_depth_m
    valid = (d > 0) & upper_ok
    d_valid = torch.where(valid, d, 0.0)
    # Block means by adaptive average pooling (the released "area" resize). Masked mean =
    # mean(d * valid) / mean(valid): bit-identical to the plain block mean when every pixel is valid.
    out_hw = (h // block_px, w // block_px)
    mean_masked = F.adaptive_avg_pool2d(d_valid[:, None], out_hw)[:, 0]
    valid_frac = F.adaptive_avg_pool2d(valid[:, None].to(torch.float32), out_hw)[:, 0]
    has_valid = valid_frac > 0
    image_frac = valid_frac.sum(dim=(1, 2), keepdim=True)
    empty_images = image_frac == 0
    if bool(empty_images.any()) and not _warned_empty_images:
        _warned_empty_images = True
        warnings.warn(
            f"depth map(s) {torch.nonzero(empty_images.flatten()).flatten().tolist()} have no valid pixel "
            f"(finite, > 0, <= max_depth_m); using {EMPTY_IMAGE_FILL_DEPTH_M} m everywhere (warned once)",
            UserWarning,
            stacklevel=3,
        )
    image_mean = mean_masked.sum(dim=(1, 2), keepdim=True) / torch.where(empty_images, 1.0, image_frac)
    image_fill = torch.where(empty_images, EMPTY_IMAGE_FILL_DEPTH_M, image_mean)
    return torch.where(has_valid, mean_masked / torch.where(has_valid, valid_frac, 1.0), image_fill)


def backproject_patches(
    depth_m: torch.Tensor,
    K,
    patch_size: int = 14,
    reso: int = 2,
    max_depth_m: float | None = None,
) -> torch.Tensor:
    """Back-project block-averaged depth to egocentric points per patch.

    Args:
        depth_m: ``(B, 1, H, W)`` depth in metres (any float dtype; invalid pixels allowed, see below).
            H and W must be multiples of ``patch_size``.
        K: ``(3, 3)`` or ``(B, 3, 3)`` intrinsics of that H x W image (numpy or torch).
        patch_size: vision-tower patch size in pixels.
        reso: sub-points per patch side (``ego3d_patch_reso``); each sub-patch is ``patch_size / reso`` px.
        max_depth_m: pixels deeper than this are invalid (e.g. a sensor's range); ``None``: no limit.

    Returns:
        ``points_cam`` float32 ``(B, (H/patch_size) * (W/patch_size), 3 * reso**2)``: patches row-major,
        per patch its reso x reso sub-points sub-row major then sub-column, each ``(x, y, z)`` with
        ``[x, y, z] = d * K^-1 [u, v, 1]`` at the sub-patch centre ``(u, v)`` and ``d`` the mean depth of
        the sub-patch.

    Invalid depth (0, negative, NaN, inf, > ``max_depth_m``) is left out of each sub-patch mean; a
    sub-patch with no valid pixel gets the mean of all valid pixels of its image; an image with no valid
    pixel at all gets ``EMPTY_IMAGE_FILL_DEPTH_M`` (2 m) and a one-time warning. The result is never NaN.
    """
    b, h, w = _check_depth_shape(depth_m, patch_size, reso)
    block_px = patch_size // reso
    K_b = _broadcast_K(K, b, depth_m.device)
    d_sub = _block_mean_depth(depth_m, block_px, max_depth_m)  # (B, Hs, Ws)
    u, v = sub_patch_centers(h, w, block_px, device=depth_m.device)
    hs, ws = v.numel(), u.numel()
    pix = torch.stack(
        [u.expand(hs, ws), v[:, None].expand(hs, ws), torch.ones(hs, ws, device=u.device)], dim=-1
    )  # (Hs, Ws, 3)
    try:
        K_inv = torch.linalg.inv(K_b)
    except RuntimeError as err:  # singular K: name the argument (validate_intrinsics explains why)
        raise ValueError(
            f"K is singular and cannot be inverted: {K_b.tolist()}; see validate_intrinsics"
        ) from err
    rays = torch.einsum("bij,hwj->bhwi", K_inv, pix)  # (B, Hs, Ws, 3), z = 1
    points = rays * d_sub[..., None]
    hp, wp = h // patch_size, w // patch_size
    points = points.reshape(b, hp, reso, wp, reso, 3).permute(0, 1, 3, 2, 4, 5)
    return points.reshape(b, hp * wp, reso * reso * 3).contiguous()


# ----------------------------------------------------------------------------------------------------
# Encoding
# ----------------------------------------------------------------------------------------------------


def frequency_encoding(points: torch.Tensor, n_freqs: int = 8) -> torch.Tensor:
    """Normalise and sinusoidally encode points, in float32.

    points: ``(..., 3 * P)`` camera-frame points in metres (P points of (x, y, z) each).
    Returns ``(..., 3 * P * (2 * n_freqs + 1))``: per coordinate ``c_n = (c - [0, 0, 2]) / 2`` then
    ``[c_n, sin(2^k c_n) for k < n_freqs, cos(2^k c_n) for k < n_freqs]``, coordinate-major.
    """
    if points.shape[-1] % 3:
        raise ValueError(
            f"points last dimension must be a multiple of 3 (x, y, z); got {tuple(points.shape)}"
        )
    pts = points.to(torch.float32)
    lead = pts.shape[:-1]
    center = torch.tensor(EGO3D_NORM_CENTER_M, dtype=torch.float32, device=pts.device)
    c = ((pts.reshape(*lead, -1, 3) - center) / EGO3D_NORM_SCALE_M).reshape(*lead, -1, 1)
    freqs = 2.0 ** torch.arange(n_freqs, dtype=torch.float32, device=pts.device)
    scaled = c * freqs  # (..., 3P, n_freqs)
    feats = torch.cat([c, torch.sin(scaled), torch.cos(scaled)], dim=-1)  # (..., 3P, 2n+1)
    return feats.reshape(*lead, -1)


class Ego3DPositionEncoding(nn.Module):
    """Ego3D position embedding: points ``(B, N, 3 reso^2)`` -> ``(B, N, hidden_size)``.

    ``position_embedding_head`` = Linear(3 reso^2 (2 n_freqs + 1), hidden), LayerNorm(hidden), ReLU,
    Linear(hidden, hidden): the released parameter names ``position_embedding_head.{0,1,3}.*``.
    The frequency features are computed in float32 and cast to the head's dtype.
    """

    def __init__(self, reso: int = 2, hidden_size: int = 1152, n_freqs: int = 8):
        super().__init__()
        self.reso = reso
        self.n_freqs = n_freqs
        self.hidden_size = hidden_size
        self.in_features = 3 * reso * reso * (2 * n_freqs + 1)
        self.position_embedding_head = nn.Sequential(
            nn.Linear(self.in_features, hidden_size),
            nn.LayerNorm(hidden_size),
            nn.ReLU(),
            nn.Linear(hidden_size, hidden_size),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Released init: Linear weights xavier-uniform with gain 0.01, biases 0; LayerNorm 1 / 0."""
        for module in self.position_embedding_head:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight, gain=0.01)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                module.reset_parameters()

    def frequency_encoding(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3 reso^2)`` metres -> float32 ``(B, N, in_features)``; see :func:`frequency_encoding`."""
        if points.shape[-1] != 3 * self.reso * self.reso:
            raise ValueError(
                f"points last dimension must be 3 * reso^2 = {3 * self.reso**2}; got {tuple(points.shape)}"
            )
        return frequency_encoding(points, self.n_freqs)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3 reso^2)`` camera-frame points (metres) -> ``(B, N, hidden_size)`` in the head's dtype."""
        feats = self.frequency_encoding(points)
        return self.position_embedding_head(feats.to(self.position_embedding_head[0].weight.dtype))


# ----------------------------------------------------------------------------------------------------
# ZoeDepth
# ----------------------------------------------------------------------------------------------------

# transformers 4.47 BEiT backbone names -> transformers 5 names, applied in order with ``re.sub``.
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


def convert_zoedepth_key(key: str) -> str:
    """One 4.47 ZoeDepth weight name -> its transformers 5 name (new names pass through)."""
    for pattern, replacement in ZOEDEPTH_KEY_MAPPING.items():
        key = re.sub(pattern, replacement, key)
    return key


def convert_zoedepth_state_dict(sd: dict, prefix: str = "vision_zoe_model.") -> dict:
    """Rename the 4.47 BEiT-backbone keys under ``prefix`` to transformers 5 names.

    Keys outside ``prefix`` are returned unchanged; the result keeps the prefix (use ``prefix=""`` for a
    bare ZoeDepth state dict). Tensors are not copied.
    """
    return {
        (prefix + convert_zoedepth_key(k[len(prefix) :]) if k.startswith(prefix) else k): v
        for k, v in sd.items()
    }


def zoedepth_config_from_dict(d: dict):
    """A transformers 5 ``ZoeDepthConfig`` from a (4.47-style) ``vision_zoe_config`` dict.

    Runtime-only 4.x keys (``_attn_implementation_autoset``, ``_name_or_path``) are dropped; the nested
    ``backbone_config`` dict becomes a ``BeitConfig`` through ZoeDepthConfig itself.
    """
    from transformers import ZoeDepthConfig

    drop = {"_attn_implementation_autoset", "_name_or_path", "transformers_version", "model_type"}
    clean = {k: v for k, v in d.items() if k not in drop}
    if isinstance(clean.get("backbone_config"), dict):
        clean["backbone_config"] = {
            k: v for k, v in clean["backbone_config"].items() if k not in drop - {"model_type"}
        }
    return ZoeDepthConfig(**clean)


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


class ZoeDepthEstimator(nn.Module):
    """Frozen wrapper: ``forward(pixel_values_01 (B,3,H,W) in [0,1]) -> depth_m (B,1,H,W)`` float32.

    Holds the library model as ``vision_zoe_model`` (the released attribute name); eval mode, no grad,
    per-image NYU/KITTI head (see :func:`estimate_depth`).
    """

    def __init__(self, zoe_model):
        super().__init__()
        self.vision_zoe_model = zoe_model
        self.vision_zoe_model.requires_grad_(False)
        self.vision_zoe_model.eval()

    @classmethod
    def from_config_dict(cls, config_dict: dict) -> ZoeDepthEstimator:
        """A randomly initialised estimator from a (4.47-style) ``vision_zoe_config`` dict."""
        from transformers import ZoeDepthForDepthEstimation

        return cls(ZoeDepthForDepthEstimation(zoedepth_config_from_dict(config_dict)))

    def load_released_state_dict(self, sd: dict, prefix: str = "vision_zoe_model."):
        """Load ``prefix``-ed (4.47 or 5 names) ZoeDepth weights; returns torch's missing/unexpected keys."""
        converted = convert_zoedepth_state_dict(sd, prefix)
        sub = {k[len(prefix) :]: v for k, v in converted.items() if k.startswith(prefix)}
        return self.vision_zoe_model.load_state_dict(sub, strict=False)

    def train(self, mode: bool = True) -> ZoeDepthEstimator:
        super().train(mode)
        self.vision_zoe_model.eval()  # frozen: always in eval mode
        return self

    def forward(self, pixel_values_01: torch.Tensor) -> torch.Tensor:
        return estimate_depth(self.vision_zoe_model, pixel_values_01)


# ----------------------------------------------------------------------------------------------------
# Visualisation
# ----------------------------------------------------------------------------------------------------


def plot_depth_and_points(
    image, depth_m, K, path, patch_size: int = 14, reso: int = 2, max_points: int = 20000
):
    """Write a PNG: the image, the depth map (colorbar in metres) and the point cloud coloured by the image.

    image: ``(3, H, W)`` or ``(H, W, 3)`` in [0, 1] (or uint8); depth_m: ``(H, W)``, ``(1, H, W)`` or
    ``(1, 1, H, W)`` metres; K: ``(3, 3)`` intrinsics of that H x W. The point cloud is the per-pixel
    back-projection (sub-sampled to ``max_points``) plus the model's sub-patch points (black dots) when
    H, W are multiples of ``patch_size``. Returns the path.
    """
    try:  # optional: a checkpoint loaded as remote code must not require matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure  # no pyplot: no global backend / figure state
    except ImportError as err:
        raise ImportError(
            "plot_depth_and_points needs matplotlib: pip install matplotlib (the [plot] extra)"
        ) from err

    img = _to_numpy64(image)
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = img.transpose(1, 2, 0)
    if img.max() > 1.0:
        img = img / 255.0
    img = np.clip(img, 0.0, 1.0)
    depth = _to_numpy64(depth_m).reshape(img.shape[:2])
    K_np = _to_numpy64(K).reshape(3, 3)
    h, w = depth.shape

    vv, uu = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    rays = np.einsum("ij,hwj->hwi", np.linalg.inv(K_np), np.stack([uu, vv, np.ones_like(uu)], -1))
    pts = rays * depth[..., None]
    valid = np.isfinite(depth) & (depth > 0)
    sel = np.flatnonzero(valid.ravel())
    if sel.size > max_points:
        sel = sel[np.linspace(0, sel.size - 1, max_points).astype(int)]
    pts_v, cols = pts.reshape(-1, 3)[sel], img.reshape(-1, 3)[sel]

    fig = Figure(figsize=(15, 5))
    FigureCanvasAgg(fig)
    ax0 = fig.add_subplot(1, 3, 1)
    ax0.imshow(img)
    ax0.set_title(f"image {w} x {h}")
    ax0.axis("off")
    ax1 = fig.add_subplot(1, 3, 2)
    im = ax1.imshow(np.where(valid, depth, np.nan), cmap="viridis")
    fig.colorbar(im, ax=ax1, fraction=0.046, pad=0.04, label="depth [m]")
    ax1.set_title("depth")
    ax1.axis("off")
    ax2 = fig.add_subplot(1, 3, 3, projection="3d")
    # Plot in a z-forward, y-up view: (x, z, -y).
    ax2.scatter(pts_v[:, 0], pts_v[:, 2], -pts_v[:, 1], c=cols, s=1, depthshade=False)
    if h % patch_size == 0 and w % patch_size == 0:
        d_t = torch.as_tensor(depth, dtype=torch.float32)[None, None]
        sub = backproject_patches(d_t, torch.as_tensor(K_np), patch_size, reso)[0].reshape(-1, 3).numpy()
        ax2.scatter(sub[:, 0], sub[:, 2], -sub[:, 1], c="k", s=2, depthshade=False)
    if len(pts_v):
        ax2.set_box_aspect(np.maximum(np.ptp(pts_v[:, [0, 2, 1]], axis=0), 1e-3))  # metric aspect
    ax2.set_xlabel("x [m]")
    ax2.set_ylabel("z [m]")
    ax2.set_zlabel("-y [m]")
    ax2.set_title("camera-frame points")
    ax2.view_init(elev=15, azim=-80)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path
