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

The ZoeDepth pipeline that estimates ``depth_m`` from the image is in ``depth_zoe.py``.

This file is a ``trust_remote_code`` Hub file: it imports only the standard library, numpy and torch
(matplotlib, optional, inside :func:`plot_depth_and_points`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .conventions import EGO3D_NORM_CENTER_M, EGO3D_NORM_SCALE_M

__all__ = [
    "EGO3D_NORM_CENTER_M",
    "EGO3D_NORM_SCALE_M",
    "Ego3DPositionEncoding",
    "backproject_patches",
    "crop_intrinsics",
    "frequency_encoding",
    "intrinsics_problems",
    "intrinsics_valid",
    "masked_area_pool",
    "plot_depth_and_points",
    "points_to_frame",
    "principal_point_outside",
    "random_resized_crop_intrinsics",
    "scale_intrinsics",
    "sub_patch_centers",
    "valid_depth_mask",
    "validate_intrinsics",
]

# Depth used for a sub-patch when its whole image has no valid depth pixel: the z of the normalisation
# centre, i.e. the encoding's neutral value.
EMPTY_IMAGE_FILL_DEPTH_M = EGO3D_NORM_CENTER_M[2]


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


#: tolerance of the pinhole structure checks (K[1, 0] relative to max(|fy|, 1); the bottom row absolute)
PINHOLE_TOL = 1e-6


def intrinsics_problems(K_b) -> dict:
    """The one pinhole-validity rule: ``K_b`` ``(B, 3, 3)`` (numpy or torch, any device) -> ``{problem: (B,)
    bool}`` True where that K has it, in the order the messages name them: ``"non_finite"`` (NaN / inf),
    ``"fx"`` / ``"fy"`` (focal length <= 0), ``"lower"`` (``K[1, 0] != 0``: a pinhole K is upper triangular,
    which also rules out a singular K), ``"bottom"`` (bottom row other than ``[0, 0, 1]``). Vectorised; no
    host synchronisation for torch."""
    torch_in = _is_torch(K_b)
    finite = (torch.isfinite(K_b) if torch_in else np.isfinite(K_b)).reshape(-1, 9).all(1)
    fx, fy, lower, bottom = K_b[:, 0, 0], K_b[:, 1, 1], K_b[:, 1, 0], K_b[:, 2]
    scale = abs(fy).clamp_min(1.0) if torch_in else np.maximum(abs(fy), 1.0)
    bottom_ok = (abs(bottom[:, 0]) <= PINHOLE_TOL) & (abs(bottom[:, 1]) <= PINHOLE_TOL)
    bottom_ok = bottom_ok & (abs(bottom[:, 2] - 1.0) <= PINHOLE_TOL)
    return {
        "non_finite": ~finite,
        "fx": finite & ~(fx > 0),
        "fy": finite & ~(fy > 0),
        "lower": finite & (abs(lower) > PINHOLE_TOL * scale),
        "bottom": finite & ~bottom_ok,
    }


def intrinsics_valid(K):
    """``(B,)`` bool (``()`` for one ``(3, 3)``): True where K is a valid pinhole matrix (the rule of
    :func:`intrinsics_problems`). numpy or torch in, same out; messages: :func:`validate_intrinsics`."""
    K_b = K.reshape(-1, 3, 3)
    bad = intrinsics_problems(K_b)
    ok = ~(bad["non_finite"] | bad["fx"] | bad["fy"] | bad["lower"] | bad["bottom"])
    return ok.reshape(K.shape[:-2])


def principal_point_outside(K_b, height=None, width=None) -> np.ndarray:
    """Where the principal point lies outside its image: the one bounds rule, inclusive ``[0, width] x
    [0, height]`` (pixels, continuous convention: the image spans ``0 .. W`` and ``0 .. H``).

    Args:
        K_b: ``(B, 3, 3)`` (or ``(3, 3)``) intrinsics in pixels, numpy / torch / nested lists.
        height, width: image size in pixels, a number or one per matrix (``(B,)``); None skips that axis.

    Returns:
        ``(B,)`` bool, True where ``cx = K[0, 2]`` is outside ``[0, width]`` or ``cy = K[1, 2]`` outside
        ``[0, height]``; False where K has a non-finite entry (:func:`validate_intrinsics` names that
        problem). Vectorised, no copy of K beyond one float64 conversion.
    """
    K_b = _to_numpy64(K_b).reshape(-1, 3, 3)
    cx, cy = K_b[:, 0, 2], K_b[:, 1, 2]
    outside = np.zeros(len(K_b), dtype=bool)
    if width is not None:
        outside |= (cx < 0) | (cx > np.asarray(width, dtype=np.float64))
    if height is not None:
        outside |= (cy < 0) | (cy > np.asarray(height, dtype=np.float64))
    return outside & np.isfinite(K_b).reshape(-1, 9).all(axis=1)


def validate_intrinsics(K, height=None, width=None, name: str = "intrinsics K"):
    """Check pinhole intrinsics; return K unchanged.

    K: ``(3, 3)`` or ``(B, 3, 3)``, numpy or torch, pixels. Raises ``ValueError`` naming the problem (and
    the batch indices) when K has another shape, a non-numeric or non-finite entry, ``fx <= 0`` or
    ``fy <= 0``, ``K[1, 0] != 0`` (a pinhole K is upper triangular; this also rules out a singular K), or
    a bottom row other than ``[0, 0, 1]``. Warns (``UserWarning``) when ``height``/``width`` (numbers, or
    one per matrix of a batch) are given and the principal point lies outside ``[0, width] x [0, height]``
    (:func:`principal_point_outside`).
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

    bad = intrinsics_problems(K_b)
    if bad["non_finite"].any():
        raise ValueError(
            f"{name} has non-finite entries{_where(bad['non_finite'])}: {K_b[bad['non_finite']][0].tolist()}"
        )
    for label, key, vals in (("fx = K[0, 0]", "fx", K_b[:, 0, 0]), ("fy = K[1, 1]", "fy", K_b[:, 1, 1])):
        if bad[key].any():
            raise ValueError(
                f"{name}: {label} must be > 0 (focal length in pixels); got {vals[bad[key]].tolist()}"
                f"{_where(bad[key])}"
            )
    if bad["lower"].any():
        raise ValueError(
            f"{name}: K[1, 0] must be 0 (pinhole K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]); got "
            f"{K_b[bad['lower']][:, 1, 0].tolist()}{_where(bad['lower'])}"
        )
    if bad["bottom"].any():
        raise ValueError(
            f"{name}: bottom row must be [0, 0, 1]; got {K_b[bad['bottom']][:, 2, :].tolist()}{_where(bad['bottom'])}"
        )
    cx, cy = K_b[:, 0, 2], K_b[:, 1, 2]
    outside = principal_point_outside(K_b, height, width)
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

    ``crop_box = (top, left, height, width)`` in pixels of the input image (the order of every crop box,
    ``conventions.CROP_BOX_ORDER``: torchvision's ``RandomResizedCrop.get_params`` ``i, j, h, w``); the
    crop is then resized to ``out_hw``.
    """
    top, left, h, w = crop_box
    return scale_intrinsics(crop_intrinsics(K, top, left), (h, w), out_hw)


# ----------------------------------------------------------------------------------------------------
# Back-projection
# ----------------------------------------------------------------------------------------------------


def median_depth_plane(depth_m: np.ndarray) -> np.ndarray:
    """A depth map of ``depth_m``'s shape holding the median of its valid (> 0, finite) pixels everywhere:
    one plane facing the camera and no shapes. (H, W) metres -> (H, W) float32 metres.

    The depth check (``--blank-depth``) feeds it at evaluation; ``--depth_dropout`` trains on it.
    """
    depth_m = np.asarray(depth_m, np.float32)
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if valid.size == 0:
        raise ValueError("median_depth_plane: the depth map has no valid pixel (all <= 0 or non-finite)")
    return np.full_like(depth_m, np.median(valid))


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


def valid_depth_mask(depth_m: torch.Tensor, max_depth_m: float | None = None) -> torch.Tensor:
    """Bool mask of the pixels holding a measurement: finite, > 0 and (if given) ``<= max_depth_m``.

    The comparisons are False for NaN, so NaN, +-inf, 0 (the invalid marker), negative depths and depths
    beyond ``max_depth_m`` are all invalid.
    """
    upper_ok = depth_m < float("inf") if max_depth_m is None else depth_m <= max_depth_m
    return (depth_m > 0) & upper_ok


def masked_area_pool(
    depth_m: torch.Tensor, out_hw: Sequence[int], max_depth_m: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The one masked-area depth resize: area means over the valid pixels only (docs/DESIGN.md section 3).

    Args:
        depth_m: ``(B, 1, H, W)`` depth in metres (any float dtype; invalid pixels allowed).
        out_hw: output ``(h, w)``; each output pixel covers the input pixels ``adaptive_avg_pool2d`` assigns it.
        max_depth_m: see :func:`valid_depth_mask`.

    Returns:
        ``(masked_mean_m, valid_frac)``, two float32 ``(B, 1, h, w)``: ``masked_mean_m = mean(d * valid)``
        over the covered pixels (the valid depth sum / covered count) and ``valid_frac = mean(valid)``; the
        mean of the valid pixels is ``masked_mean_m / valid_frac`` where ``valid_frac > 0`` (bit-identical
        to the plain area mean when every pixel is valid, so holes never pull depths towards 0). Where an
        output pixel covers no valid pixel, the caller decides: the processor keeps it invalid (0), the
        back-projection fills it (:func:`backproject_patches`).
    """
    d = depth_m.to(torch.float32)
    valid = valid_depth_mask(d, max_depth_m)
    d_valid = torch.where(valid, d, 0.0)
    size = (int(out_hw[0]), int(out_hw[1]))
    return F.adaptive_avg_pool2d(d_valid, size), F.adaptive_avg_pool2d(valid.to(torch.float32), size)


_warned_empty_images = False


def _block_mean_depth(depth_m: torch.Tensor, block_px: int, max_depth_m: float | None) -> torch.Tensor:
    """Mean of the valid pixels in each ``block_px`` block -> (B, H/block, W/block), float32, no NaN.

    Valid: finite, > 0 and (if ``max_depth_m``) <= max_depth_m. A block without a valid pixel gets the
    mean valid depth of its image; an image without any valid pixel gets ``EMPTY_IMAGE_FILL_DEPTH_M``
    (with a one-time warning).
    """
    global _warned_empty_images
    _, _, h, w = depth_m.shape
    mean_masked, valid_frac = masked_area_pool(depth_m, (h // block_px, w // block_px), max_depth_m)
    mean_masked, valid_frac = mean_masked[:, 0], valid_frac[:, 0]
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


def points_to_frame(points_cam: torch.Tensor, T_frame_from_cam: torch.Tensor) -> torch.Tensor:
    """Camera-frame points into another frame (e.g. the robot's), in float32.

    points_cam: ``(B, N, 3 * P)`` metres (the layout of :func:`backproject_patches`); T_frame_from_cam:
    ``(B, 4, 4)`` rigid transforms (camera axes as K's: x right, y down, z forward). Returns ``(B, N, 3 * P)``
    with every ``(x, y, z)`` replaced by ``R p + t``.
    """
    b, n, c = points_cam.shape
    T = T_frame_from_cam.to(device=points_cam.device, dtype=torch.float32)
    if T.shape != (b, 4, 4):
        raise ValueError(
            f"T_frame_from_cam must be ({b}, 4, 4) for points {tuple(points_cam.shape)}, got {tuple(T.shape)}"
        )
    p = points_cam.to(torch.float32).reshape(b, n * (c // 3), 3)
    out = torch.baddbmm(T[:, None, :3, 3], p, T[:, :3, :3].transpose(1, 2))
    return out.reshape(b, n, c)


def frequency_encoding(
    points: torch.Tensor,
    n_freqs: int = 8,
    center_m: Sequence[float] = EGO3D_NORM_CENTER_M,
    scale_m: float = EGO3D_NORM_SCALE_M,
) -> torch.Tensor:
    """Normalise and sinusoidally encode points, in float32.

    points: ``(..., 3 * P)`` points in metres (P points of (x, y, z) each), camera frame (released) or a
    common frame (several cameras with extrinsics). Returns ``(..., 3 * P * (2 * n_freqs + 1))``: per
    coordinate ``c_n = (c - center_m) / scale_m`` (released ``[0, 0, 2]`` / ``2``) then
    ``[c_n, sin(2^k c_n) for k < n_freqs, cos(2^k c_n) for k < n_freqs]``, coordinate-major.
    """
    if points.shape[-1] % 3:
        raise ValueError(
            f"points last dimension must be a multiple of 3 (x, y, z); got {tuple(points.shape)}"
        )
    pts = points.to(torch.float32)
    lead = pts.shape[:-1]
    center = torch.tensor(tuple(center_m), dtype=torch.float32, device=pts.device)
    c = ((pts.reshape(*lead, -1, 3) - center) / float(scale_m)).reshape(*lead, -1, 1)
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

    def __init__(
        self,
        reso: int = 2,
        hidden_size: int = 1152,
        n_freqs: int = 8,
        center_m: Sequence[float] = EGO3D_NORM_CENTER_M,
        scale_m: float = EGO3D_NORM_SCALE_M,
    ):
        super().__init__()
        self.reso = reso
        self.n_freqs = n_freqs
        self.center_m = tuple(float(c) for c in center_m)
        self.scale_m = float(scale_m)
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
        return frequency_encoding(points, self.n_freqs, self.center_m, self.scale_m)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3 reso^2)`` points (metres; camera or common frame) -> ``(B, N, hidden_size)`` in the head's
        dtype."""
        feats = self.frequency_encoding(points)
        return self.position_embedding_head(feats.to(self.position_embedding_head[0].weight.dtype))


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
