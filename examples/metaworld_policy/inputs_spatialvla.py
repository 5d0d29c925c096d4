"""SpatialVLA model inputs: images, metric depth, camera intrinsics and the text batch, converted and checked.

A ``trust_remote_code`` Hub file (imports numpy, torch, PIL and, relatively, ``conventions``, ``ego3d`` and
``validation``). ``SpatialVLAProcessor`` calls these functions; the input contract they implement (what is
converted, what raises) is docs/INPUTS.md, the geometry docs/DESIGN.md section 3 and section 7.

* Images: PIL images of 8-bit modes or uint8 arrays ``(H, W, 3)`` / ``(H, W, 4)`` / ``(H, W)`` -> RGB PIL
  images (:func:`to_pil`); the image processor resizes them to ``S x S`` and rescales by 1/255, and must not
  normalise, crop or pad (:func:`check_image_processor`, :func:`image_processor_kwargs`); another rescale
  is honoured with a UserWarning (the pixels leave [0, 1], which the model's forward refuses).
* Depth: one ``(H, W)`` map per image, registered to it, metres (or millimetres with ``depth_unit="mm"``),
  finite and ``>= 0`` with 0 marking a missing reading (:func:`depth_metres`), with a plausible median over
  the valid pixels (:func:`check_depth_plausible`: 1 cm to 20 m, else a unit mistake; the one check the
  processor, the dataset converter, the reader, the collector and the server share), resized to ``S x S``
  by the masked-area rule (:func:`resize_depths`, ``ego3d.masked_area_pool``).
* Intrinsics: pinhole K at each image's own size, validated (``ego3d.validate_intrinsics``) and scaled by
  ``(S / W, S / H)`` in float32 exactly as released (:func:`given_intrinsics`, :func:`camera_intrinsics`).
* Text batch: the call's text options (:func:`check_option_values`, :func:`check_text_options`: only those
  the fixed prompt layout allows) and the padded ``(B, L)`` id matrix (:func:`padded_length`,
  :func:`place_rows`).

Depth resize rule (decision). An output pixel is the mean of the *valid* input pixels it covers; where it
covers none it stays invalid (0), and the model's back-projection fills that sub-patch with its image's mean
valid depth (``ego3d.backproject_patches``): one masked-area rule (``ego3d.masked_area_pool``), one fill, in
one place. The released model's depth (ZoeDepth estimates) has no invalid pixel; for such maps the masked
mean is bit-identical to the plain area mean of the released code, so the released numbers are unchanged,
and a sensor's holes (0 / NaN) never pull a depth towards 0.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image

from .conventions import DEPTH_UNITS, MAX_DEPTH_M
from .ego3d import masked_area_pool, scale_intrinsics, validate_intrinsics
from .validation import describe

__all__ = [
    "DEPTH_MEDIAN_SAMPLES",
    "PLAUSIBLE_DEPTH_MEDIAN_M",
    "RGB_CONVERTIBLE_MODES",
    "as_list",
    "camera_intrinsics",
    "check_camera",
    "check_depth_plausible",
    "check_image_option_names",
    "check_image_processor",
    "check_option_values",
    "check_text_options",
    "depth_batch",
    "depth_median",
    "depth_metres",
    "extrinsic_batch",
    "flatten_views",
    "normalize_state",
    "views_per_sample",
    "given_intrinsics",
    "image_processor_kwargs",
    "padded_length",
    "place_rows",
    "resize_depth",
    "resize_depths",
    "to_numpy",
    "to_pil",
    "warn_pixel_range",
]

#: PIL modes converted to RGB (alpha dropped, with a warning when some pixel is not opaque)
_ALPHA_MODES = ("RGBA", "LA", "PA", "RGBa", "La")
RGB_CONVERTIBLE_MODES = ("RGB", "RGBX", "L", "1", "P", "CMYK", "YCbCr", *_ALPHA_MODES)
_ACCEPTED_IMAGES = (
    "a PIL image (8-bit mode: RGB, RGBA, L, LA, P, CMYK, YCbCr or 1) or a uint8 array / tensor of shape "
    "(H, W, 3), (H, W, 4) or (H, W)"
)


# ----------------------------------------------------------------------------------------------- generic
def to_numpy(x) -> np.ndarray:
    """torch / numpy / nested lists -> numpy (no copy where possible)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def as_list(x, name: str) -> list:
    """A single item or a sequence of items -> non-empty list (``ValueError`` / ``TypeError`` naming ``name``)."""
    if x is None:
        raise ValueError(f"`{name}` is required")
    if isinstance(x, (str, bytes, Image.Image)):
        return [x]
    if isinstance(x, (np.ndarray, torch.Tensor)):
        if x.ndim in (2, 3):  # one image (H, W[, C]) / one depth map
            return [x]
        if x.ndim != 4 and name == "images":
            raise ValueError(f"`images` as one array must be (H, W, C) or (B, H, W, C), got {describe(x)}")
        return list(x)
    if isinstance(x, dict):
        raise TypeError(f"`{name}` must be one item or a list of items, got a dict")
    try:
        out = list(x)
    except TypeError:
        raise TypeError(f"`{name}` must be one item or a list of items, got {describe(x)}") from None
    if not out:
        raise ValueError(f"`{name}` is empty: pass at least one")
    return out


# ----------------------------------------------------------------------------------------------- images
def _warn_transparent(alpha_min: int, where: str) -> None:
    if alpha_min < 255:
        warnings.warn(
            f"{where} has transparent pixels (alpha down to {alpha_min}); the alpha channel is dropped "
            "(RGBA -> RGB, no compositing onto a background)",
            UserWarning,
            stacklevel=4,
        )


def _array_dtype_hint(arr: np.ndarray) -> str:
    """How to turn a non-uint8 image array into uint8, for the error message."""
    if arr.dtype.kind == "f":
        finite = np.isfinite(arr)
        if not finite.all():
            return f"it holds {int((~finite).sum())} NaN/inf value(s)"
        lo, hi = float(arr.min()), float(arr.max())
        if lo >= 0 and hi <= 1:
            return f"values in [{lo:g}, {hi:g}]: pass (image * 255).round().astype(np.uint8)"
        return f"values in [{lo:g}, {hi:g}]: scale them to 0..255 and cast with .astype(np.uint8)"
    if arr.dtype.kind in "iu":
        return f"values up to {int(arr.max())}: scale {arr.dtype} pixels to 0..255 (e.g. >> 8 for 16 bit)"
    return "convert it to 8-bit RGB"


def to_pil(image, index: int = 0) -> Image.Image:
    """One image -> RGB PIL image; the conversions and refusals are listed in docs/INPUTS.md.

    PIL images of 8-bit modes are converted to RGB (alpha dropped with a warning if any pixel is not
    opaque); 16-bit / 32-bit / float modes raise (PIL would clip them to white or black). Arrays must be
    uint8 ``(H, W, 3)``, ``(H, W, 4)`` (alpha dropped as above) or ``(H, W)`` / ``(H, W, 1)`` (grey).
    A sample given as a list (transformers' nested ``[[image], ...]`` format) must hold exactly one image.
    """
    where = f"images[{index}]"
    if isinstance(image, (list, tuple)):
        if len(image) != 1:
            raise ValueError(
                f"{where} holds {len(image)} images: SpatialVLA takes exactly one image per sample (every prompt "
                "starts with the image tokens of one view); pass B images, or [[image], ...]"
            )
        image = image[0]
    if isinstance(image, Image.Image):
        w, h = image.size
        if w == 0 or h == 0:
            raise ValueError(f"{where} is an empty {w}x{h} image")
        mode = image.mode
        if mode == "RGB":
            return image
        if mode not in RGB_CONVERTIBLE_MODES:
            hint = (
                ": 16-bit, 32-bit and float pixels have no fixed range (PIL's convert would clip them to white "
                "or black); scale them to 0..255 and build an 8-bit RGB image"
                if mode.startswith(("I", "F"))
                else ""
            )
            raise ValueError(
                f"{where} has PIL mode {mode!r}{hint}; accepted modes: {list(RGB_CONVERTIBLE_MODES)}"
            )
        if mode == "P" and "transparency" in image.info:
            image, mode = image.convert("RGBA"), "RGBA"
        if mode in _ALPHA_MODES:
            _warn_transparent(image.getchannel("A").getextrema()[0], where)
        return image.convert("RGB")
    if not isinstance(image, (np.ndarray, torch.Tensor)):
        hint = " (a file path? open it with PIL.Image.open(path))" if isinstance(image, (str, bytes)) else ""
        raise TypeError(f"{where} must be {_ACCEPTED_IMAGES}; got {describe(image)}{hint}")
    arr = to_numpy(image)
    if arr.size == 0:
        raise ValueError(f"{where} is empty (shape {arr.shape})")
    if arr.dtype != np.uint8:
        raise ValueError(f"{where} must be uint8 (0..255), got dtype {arr.dtype} ({_array_dtype_hint(arr)})")
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim == 2:
        return Image.fromarray(np.ascontiguousarray(arr)).convert("RGB")
    if arr.ndim == 3 and arr.shape[-1] == 4:
        _warn_transparent(int(arr[..., 3].min()), where)
        arr = arr[..., :3]
    if arr.ndim != 3 or arr.shape[-1] != 3:
        channels_first = arr.ndim == 3 and arr.shape[0] in (1, 3, 4)
        hint = ": channels first? pass image.transpose(1, 2, 0)" if channels_first else ""
        raise ValueError(f"{where} must have shape (H, W, 3), (H, W, 4) or (H, W), got {arr.shape}{hint}")
    return Image.fromarray(np.ascontiguousarray(arr), mode="RGB")


#: the rescale every released checkpoint was trained with (uint8 pixels -> [0, 1])
RESCALE_FACTOR = 1 / 255


def _rescale_problem(do_rescale, rescale_factor) -> str | None:
    """Why ``do_rescale`` / ``rescale_factor`` move pixel values out of [0, 1] (None when they keep it)."""
    if do_rescale is False:
        return "do_rescale=False (pixel_values stay in [0, 255])"
    if rescale_factor is not None and abs(float(rescale_factor) - RESCALE_FACTOR) > 1e-9:
        return f"rescale_factor={rescale_factor!r} (the released pixels are uint8 * 1/255)"
    return None


def warn_pixel_range(problem: str, where: str, stacklevel: int = 4) -> None:
    """UserWarning: an honoured image-processor setting puts ``pixel_values`` outside the model's [0, 1]
    (``stacklevel`` counted from this function, so that the warning points at the user's call)."""
    warnings.warn(
        f"{where}: {problem} gives pixel_values outside [0, 1]; SpatialVLA expects uint8 pixels rescaled by "
        "1/255 (it normalises with mean = std = 0.5 itself), and its forward refuses pixel values outside [0, 1]",
        UserWarning,
        stacklevel=stacklevel,
    )


def check_image_processor(image_processor) -> None:
    """The model normalises pixels itself: ``do_normalize=True`` raises; a rescale other than 1/255 is kept
    (the image processor's own setting) with a UserWarning, as the pixels then leave [0, 1]."""
    if image_processor is None:
        return
    if getattr(image_processor, "do_normalize", False):
        raise ValueError(
            "the image processor has do_normalize=True, but SpatialVLA normalises pixel values inside the "
            "model (mean = std = 0.5): set do_normalize=False (pixel_values must stay in [0, 1])"
        )
    factor = getattr(image_processor, "rescale_factor", RESCALE_FACTOR)
    problem = _rescale_problem(getattr(image_processor, "do_rescale", True), factor)
    if problem is not None:
        warn_pixel_range(problem, "the image processor has")


def check_image_option_names(images_kwargs: dict, accepted: Sequence[str]) -> None:
    """Names in ``images_kwargs`` that are not options of the image processor (``accepted``) raise
    ``TypeError`` listing the valid ones."""
    unknown = sorted(k for k in images_kwargs if k not in accepted)
    if unknown:
        valid = list(accepted)
        raise TypeError(f"images_kwargs {unknown} are not options of the image processor; valid: {valid}")


def image_processor_kwargs(images_kwargs: dict, image_size: int, num_image_tokens: int) -> dict:
    """``images_kwargs`` for the image processor, minus ``return_tensors`` (the call's own).

    A rescale other than 1/255 is passed through with a UserWarning (pixels leave [0, 1]; the model's pixel
    check refuses them). Settings that would break the model's contract otherwise raise ``ValueError`` naming
    them: ``do_normalize=True`` (the model normalises itself), another size than S x S, no resize, a crop or pad
    (the intrinsics are scaled by the resize only), another ``image_seq_length``.
    """
    kw = {k: v for k, v in images_kwargs.items() if k != "return_tensors" and v is not None}
    s = image_size
    problems = []
    if kw.get("do_normalize"):
        problems.append("do_normalize=True (the model normalises with mean = std = 0.5 itself)")
    if kw.get("do_resize") is False:
        problems.append("do_resize=False (every image is resized to the model input)")
    if "size" in kw and dict(kw["size"]) != {"height": s, "width": s}:
        problems.append(f"size={kw['size']} (the model input is {{'height': {s}, 'width': {s}}})")
    for key in ("do_center_crop", "do_pad", "crop_size", "pad_size"):
        if kw.get(key):
            problems.append(f"{key}={kw[key]!r} (a crop or pad would have to update the intrinsics)")
    if "image_seq_length" in kw and int(kw["image_seq_length"]) != num_image_tokens:
        problems.append(f"image_seq_length={kw['image_seq_length']} (the model has {num_image_tokens})")
    if problems:
        raise ValueError("images_kwargs not supported by SpatialVLA: " + "; ".join(problems))
    if "do_rescale" in kw or "rescale_factor" in kw:
        problem = _rescale_problem(kw.get("do_rescale"), kw.get("rescale_factor"))
        if problem is not None:
            warn_pixel_range(problem, "images_kwargs", stacklevel=5)  # __call__ -> _pixel_values -> here
    return kw


# ----------------------------------------------------------------------------------------------- depth
#: plausible range (metres) of the median of a depth map's valid pixels; outside it the map is almost always
#: in another unit than declared (docs/INPUTS.md, "Depth plausibility")
PLAUSIBLE_DEPTH_MEDIAN_M = (0.01, 20.0)
#: at most about this many pixels enter the median (an even subsample of larger maps / stacks of maps)
DEPTH_MEDIAN_SAMPLES = 1 << 16
_MAX_SAMPLED_FRAMES = 64


def _depth_subsample(depth: np.ndarray, max_samples: int = DEPTH_MEDIAN_SAMPLES) -> np.ndarray:
    """``(..., H, W)`` (or 1-D) values -> a flat subsample of at most about ``max_samples`` of them: up to 64
    evenly spaced frames of the leading axes, each strided by the same step along H and W from a centred
    offset, so that the sampled rows / columns are symmetric about the map's centre (no copy of the whole
    array)."""
    if depth.ndim < 2:
        flat = depth.reshape(-1)
        return flat[:: max(1, math.ceil(flat.size / max_samples))]
    frames = depth.reshape(-1, *depth.shape[-2:])
    n, h, w = frames.shape
    per_frame = max(1, max_samples // max(1, min(n, _MAX_SAMPLED_FRAMES)))
    step = max(1, math.ceil(math.sqrt(h * w / per_frame)))
    top, left = ((h - 1) % step) // 2, ((w - 1) % step) // 2
    strided = frames[:, top::step, left::step]  # a view: only the sampled pixels are copied below
    if n > _MAX_SAMPLED_FRAMES:
        strided = strided[np.linspace(0, n - 1, _MAX_SAMPLED_FRAMES).round().astype(np.int64)]
    return strided.reshape(-1)


def depth_median(depth, unit: str = "m", max_samples: int = DEPTH_MEDIAN_SAMPLES) -> dict:
    """Median and range of the valid pixels (finite and > 0) of depth in ``unit`` ("m" or "mm"), from an even
    subsample of at most about ``max_samples`` pixels (:func:`_depth_subsample`; exact for maps up to 256 x
    256). Vectorised: one strided view, one mask, one ``np.median``.

    Args:
        depth: ``(H, W)``, ``(T, H, W)``, ``(B, 1, H, W)``, ... numpy / torch, float or integer.
        unit: the unit the values are in (``DEPTH_UNITS``).

    Returns:
        ``{"median_m", "min_m", "max_m"}`` (floats, metres; NaN when no sampled pixel is valid) and
        ``"valid_fraction"`` (share of sampled pixels that are valid, 0 for an empty subsample).
    """
    sample = _depth_subsample(to_numpy(depth), max_samples).astype(np.float64)
    valid = sample[np.isfinite(sample) & (sample > 0)] * DEPTH_UNITS[unit]
    if valid.size == 0:
        nan = float("nan")
        return {"median_m": nan, "min_m": nan, "max_m": nan, "valid_fraction": 0.0}
    return {
        "median_m": float(np.median(valid)),
        "min_m": float(valid.min()),
        "max_m": float(valid.max()),
        "valid_fraction": valid.size / sample.size,
    }


def _median_plausible(median_m: float) -> bool:
    """True when ``median_m`` (metres) lies in the closed ``PLAUSIBLE_DEPTH_MEDIAN_M``; a median within float32
    rounding (relative 2**-23) of a bound counts as on it (a float32 map of exactly 1 cm has
    ``np.float32(0.01) < 0.01``). NaN (no valid pixel) passes."""
    lo, hi = PLAUSIBLE_DEPTH_MEDIAN_M
    if math.isnan(median_m) or lo <= median_m <= hi:
        return True
    return bool(
        np.isclose(median_m, lo, rtol=2**-23, atol=0) or np.isclose(median_m, hi, rtol=2**-23, atol=0)
    )


def _unit_mistake(median_m: float, declared_unit: str, integer: bool) -> str:
    """The likely unit mistake behind an implausible median (metres) of depth declared in ``declared_unit``."""
    too_near = median_m < PLAUSIBLE_DEPTH_MEDIAN_M[0]
    if declared_unit == "mm" and too_near and integer:
        return (
            "looks like metres stored as integer millimetres (metres cast to uint16 keep only 0, 1, 2, ...; "
            "store np.round(depth_m * 1000).astype(np.uint16), or give float metres)"
        )
    if declared_unit == "mm" and too_near:
        return "looks like metres given as millimetres (give them as metres, or multiply by 1000)"
    if declared_unit == "mm":
        return (
            "looks like a finer unit than millimetres given as millimetres (e.g. 0.1 mm or micrometres; a "
            "sensor depth scale other than 0.001 m): convert to millimetres or metres first"
        )
    if too_near:
        return (
            "looks like another unit than metres (metres divided by 1000 twice? a normalised or inverse "
            "depth / disparity?): give metric depth in metres"
        )
    return (
        "looks like millimetres given as metres (declare them as millimetres, or divide by 1000; "
        "centimetres: divide by 100)"
    )


def check_depth_plausible(
    depth,
    *,
    declared_unit: str = "m",
    name: str = "depth",
    allow_implausible: bool = False,
    opt_out: str | None = "allow_implausible_depth=True",
) -> float:
    """Refuse depth whose valid median lies outside ``PLAUSIBLE_DEPTH_MEDIAN_M`` (a unit mistake).

    Args:
        depth: one map ``(H, W)`` or a stack ``(..., H, W)`` (an episode, a dataset column), numpy / torch,
            in ``declared_unit``: ``"m"`` (metres) or ``"mm"`` (millimetres, integer or float). Invalid
            pixels (0, NaN, inf, negative) are ignored.
        name: how the message calls the depth (``"depth[0]"``, ``"ep003.npz: depth_mm"``, ...).
        allow_implausible: skip the check (sensors that really see closer than 1 cm or farther than 20 m).
        opt_out: how the caller's user sets ``allow_implausible`` (named in the message; None: no opt-out).

    Returns:
        The median of the valid pixels in metres (:func:`depth_median`, a subsample of at most
        ``DEPTH_MEDIAN_SAMPLES`` pixels); NaN when no pixel is valid (an empty map is not an error here).

    Raises:
        ValueError: naming the median, the valid range, the declared unit and the likely mistake.
    """
    if declared_unit not in DEPTH_UNITS:
        raise ValueError(f"declared_unit must be one of {list(DEPTH_UNITS)}, got {declared_unit!r}")
    d = to_numpy(depth)
    summary = depth_median(d, declared_unit)
    median_m = summary["median_m"]
    lo, hi = PLAUSIBLE_DEPTH_MEDIAN_M
    if allow_implausible or _median_plausible(median_m):
        return median_m
    per_unit = DEPTH_UNITS[declared_unit]
    unit_name = {"m": "metres", "mm": "millimetres"}.get(declared_unit, declared_unit)
    escape = f"; if your sensor really sees this, pass {opt_out}" if opt_out else ""
    raise ValueError(
        f"{name}: median valid depth {median_m:.4g} m (valid pixels {summary['min_m'] / per_unit:.4g} to "
        f"{summary['max_m'] / per_unit:.4g} in the declared {unit_name}) is outside the plausible "
        f"{lo:g} m to {hi:g} m: {_unit_mistake(median_m, declared_unit, d.dtype.kind in 'iu')}{escape}"
    )


def depth_metres(
    depth_map, index: int, image_wh: tuple[int, int], unit: str, allow_implausible: bool = False
) -> np.ndarray:
    """One depth map as given -> (H, W) float32 metres, validated (see ``SpatialVLAProcessor.__call__``):
    numeric, finite, ``>= 0``, at most ``MAX_DEPTH_M``, a plausible valid median
    (:func:`check_depth_plausible`, unless ``allow_implausible``) and registered to its image."""
    where = f"depth[{index}]"
    if not isinstance(depth_map, (np.ndarray, torch.Tensor, list, tuple)):
        raise TypeError(f"{where} must be an (H, W) array / tensor of depths, got {describe(depth_map)}")
    d = to_numpy(depth_map)
    if d.dtype.kind not in "fiu":
        raise TypeError(f"{where} must be numeric (float metres or integer millimetres), got {describe(d)}")
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"{where} must be a non-empty (H, W) or (1, H, W) map, got shape {d.shape}")
    if d.dtype.kind in "iu" and unit == "m":
        raise ValueError(
            f"{where} is {d.dtype}: integer depth is millimetres (LeRobot datasets, RGB-D drivers); pass "
            "depth_unit='mm' to convert it (0 = no reading), or float metres"
        )
    given = d
    d = d.astype(np.float32, copy=False)
    if DEPTH_UNITS[unit] != 1.0:
        d = d * np.float32(DEPTH_UNITS[unit])
    shallowest, deepest = float(d.min()), float(d.max())  # NaN propagates into both
    if not shallowest >= 0:  # False for NaN and negative values
        bad = ~(d >= 0)
        r, c = np.unravel_index(int(np.argmax(bad)), d.shape)
        raise ValueError(
            f"{where} has {int(bad.sum())} NaN or negative pixel(s), the first at row {r}, col {c}: "
            f"{d[r, c]}; depth must be finite and >= 0 (metres), with 0 marking a missing reading"
        )
    if not deepest <= MAX_DEPTH_M:
        r, c = np.unravel_index(int(np.argmax(d)), d.shape)
        hint = (
            "inf is not a depth: mark missing readings with 0"
            if deepest == float("inf")
            else ("millimetres? pass depth_unit='mm'")
        )
        raise ValueError(f"{where} reaches {deepest} m at row {r}, col {c} (limit {MAX_DEPTH_M:g} m): {hint}")
    check_depth_plausible(given, declared_unit=unit, name=where, allow_implausible=allow_implausible)
    h, w = d.shape
    iw, ih = image_wh
    if (h, w) != (ih, iw):
        if abs(h * iw - w * ih) > 0.01 * h * iw:
            raise ValueError(
                f"{where} is {h}x{w} (HxW) but images[{index}] is {ih}x{iw}: depth must be registered to the "
                "image (same field of view, same aspect ratio); align or crop it to the image first"
            )
        warnings.warn(
            f"{where} is {h}x{w} (HxW), images[{index}] is {ih}x{iw}: same aspect ratio, so both are resized "
            "to the model input",
            UserWarning,
            stacklevel=4,
        )
    return d


def resize_depths(depth_maps: Sequence, size: int = 224) -> torch.Tensor:
    """Resize B depth maps (each (H_i,W_i), metres) to (B,1,size,size), keeping invalid pixels invalid.

    Rule ("masked area", ``ego3d.masked_area_pool``): each output pixel is the mean of the *valid* input
    pixels it covers (``adaptive_avg_pool2d`` of ``depth * valid`` divided by that of ``valid``); it is 0
    (invalid) when it covers no valid pixel. Invalid = 0, negative or NaN/inf. Downsampling therefore
    averages like ``mode="area"`` without letting holes pull depths towards 0; upsampling (an output pixel
    inside one input pixel) copies the covering pixel's depth. Maps of equal size are pooled in one call.

    Returns:
        (B,1,size,size) float32 tensor, metres, 0 where invalid.
    """
    maps = [_depth_map(d) for d in depth_maps]
    out = torch.zeros(len(maps), 1, size, size)
    groups: dict[tuple, list[int]] = {}
    for i, d in enumerate(maps):
        groups.setdefault(d.shape, []).append(i)
    for idx in groups.values():
        num, den = masked_area_pool(torch.from_numpy(np.stack([maps[i] for i in idx]))[:, None], (size, size))
        out[idx] = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return out


def resize_depth(depth_m, size: int = 224) -> torch.Tensor:
    """One depth map (H,W) in metres -> (1,size,size) float32 (rule in :func:`resize_depths`)."""
    return resize_depths([depth_m], size)[0]


def _depth_map(depth_m) -> np.ndarray:
    """One depth map (H,W) or (1,H,W) -> (H,W) float32 (invalid pixels kept as they are)."""
    d = to_numpy(depth_m).astype(np.float32)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"each depth map must be a non-empty (H, W) (or (1, H, W)), got shape {d.shape}")
    return d


def depth_batch(
    depth,
    sizes_wh: np.ndarray,
    image_size: int,
    depth_unit: str = "m",
    allow_implausible_depth: bool = False,
) -> torch.Tensor:
    """Per-image depth maps (metres, or millimetres with ``depth_unit="mm"``) -> (B,1,S,S) float32 metres.

    ``sizes_wh`` is the (B, 2) (width, height) of the images. Each map is validated (:func:`depth_metres`:
    finite, >= 0, a plausible valid median unless ``allow_implausible_depth``, registered to its image) and
    then resized with :func:`resize_depths`.
    """
    if depth_unit not in DEPTH_UNITS:
        raise ValueError(f"depth_unit must be one of {list(DEPTH_UNITS)}, got {depth_unit!r}")
    if isinstance(depth, (np.ndarray, torch.Tensor)):
        maps = list(depth) if depth.ndim >= 3 else [depth]
    elif isinstance(depth, (list, tuple)):
        maps = list(depth)
    else:
        raise TypeError(f"depth must be one (H, W) map or a list of B maps, got {describe(depth)}")
    batch_size = len(sizes_wh)
    if len(maps) != batch_size:
        raise ValueError(f"got {len(maps)} depth maps for {batch_size} images")
    metres = [
        depth_metres(d, i, tuple(sizes_wh[i]), depth_unit, allow_implausible_depth)
        for i, d in enumerate(maps)
    ]
    return resize_depths(metres, image_size)


# ----------------------------------------------------------------------------------------------- intrinsics
def check_camera(key: str, cam: dict) -> dict:
    """One ``intrinsic_config`` entry: ``{"intrinsic": valid 3x3 K, "height": H > 0, "width": W > 0}``."""
    if not isinstance(cam, dict) or not {"intrinsic", "height", "width"} <= set(cam):
        got = sorted(cam) if isinstance(cam, dict) else describe(cam)
        raise ValueError(
            f"intrinsic for {key!r} must be {{'intrinsic': 3x3, 'height': H, 'width': W}}, got {got}"
        )
    for side in ("height", "width"):
        v = cam[side]
        if (
            isinstance(v, bool)
            or not isinstance(v, (int, float, np.number))
            or not (np.isfinite(v) and v > 0)
        ):
            raise ValueError(f"intrinsic for {key!r}: {side} must be a positive number of pixels, got {v!r}")
    validate_intrinsics(
        cam["intrinsic"], cam["height"], cam["width"], name=f"intrinsic_config[{key!r}]['intrinsic']"
    )
    return cam


def camera_intrinsics(cam: dict, image_size: int) -> np.ndarray:
    """(3,3) float32 K of one ``intrinsic_config`` camera ``{"intrinsic", "height", "width"}`` scaled to the
    ``image_size`` model input (the float32 product of the released processor)."""
    k = np.asarray(cam["intrinsic"], dtype=np.float32)
    return scale_intrinsics(k, (cam["height"], cam["width"]), (image_size, image_size))


def given_intrinsics(intrinsic, sizes_wh: np.ndarray, image_size: int) -> np.ndarray:
    """(B,3,3) float32 K at the model input from ``intrinsic`` given **at each image's original size**.

    Args:
        intrinsic: (3,3), (B,3,3) or a list of B 3x3 matrices (numpy, torch or lists).
        sizes_wh: (B,2) original (width, height) of each image.
        image_size: S, the model input side.
    """
    b = len(sizes_wh)
    try:
        k = np.asarray(
            to_numpy(intrinsic) if not isinstance(intrinsic, list) else [to_numpy(m) for m in intrinsic],
            dtype=np.float64,
        )
    except (TypeError, ValueError):
        raise TypeError(
            f"intrinsic must be a numeric (3, 3), ({b}, 3, 3) or list of {b} 3x3, got {describe(intrinsic)}"
        ) from None
    if k.shape == (3, 3):
        k = np.broadcast_to(k, (b, 3, 3))
    if k.shape != (b, 3, 3):
        raise ValueError(f"intrinsic must be (3, 3) or ({b}, 3, 3), got {k.shape}")
    validate_intrinsics(k, height=sizes_wh[:, 1], width=sizes_wh[:, 0], name="intrinsic")
    return scale_intrinsics(k.astype(np.float32), (sizes_wh[:, 1], sizes_wh[:, 0]), (image_size, image_size))


# ----------------------------------------------------------------------------------------------- text batch
#: the ``return_tensors`` values a call accepts
RETURN_TENSORS = ("pt", "np", None)
#: text keywords the processor honours; any other text keyword set to a value raises
HONOURED_TEXT_KWARGS = (
    "padding", "max_length", "pad_to_multiple_of", "padding_side", "return_tensors", "return_attention_mask",
    "return_token_type_ids", "truncation", "add_special_tokens", "lowercase", "verbose",
)  # fmt: skip
_PADDING = {True: "longest", None: "longest", "longest": "longest", False: "do_not_pad", "do_not_pad": "do_not_pad",
            "max_length": "max_length"}  # fmt: skip


def check_option_values(options: dict) -> None:
    """``padding_side``, ``return_tensors``, ``lowercase``, ``depth_unit`` and ``allow_implausible_depth`` of
    one keyword group."""
    if "padding_side" in options and options["padding_side"] not in ("left", "right"):
        raise ValueError(f"padding_side must be 'left' or 'right', got {options['padding_side']!r}")
    if "return_tensors" in options and options["return_tensors"] not in RETURN_TENSORS:
        raise ValueError(
            f"return_tensors must be one of {list(RETURN_TENSORS)}, got {options['return_tensors']!r}"
        )
    if "lowercase" in options and not isinstance(options["lowercase"], bool):
        raise TypeError(f"lowercase must be True or False, got {describe(options['lowercase'])}")
    if "depth_unit" in options and options["depth_unit"] not in DEPTH_UNITS:
        raise ValueError(f"depth_unit must be one of {list(DEPTH_UNITS)}, got {options['depth_unit']!r}")
    if "allow_implausible_depth" in options and not isinstance(options["allow_implausible_depth"], bool):
        raise TypeError(
            f"allow_implausible_depth must be True or False, got {describe(options['allow_implausible_depth'])}"
        )


def check_text_options(text_kw: dict, merged: dict) -> None:
    """The merged options (after the tokenizer's settings) are ones this processor honours: text options
    outside ``HONOURED_TEXT_KWARGS`` and multimodal extras may only be off; ``truncation`` and
    ``add_special_tokens`` would change the fixed prompt layout (docs/ARCHITECTURE.md, "Token layout")."""
    check_option_values(text_kw)
    check_option_values(merged)
    off = (None, False, 0, "do_not_truncate")
    ignored = sorted(k for k, v in text_kw.items() if k not in HONOURED_TEXT_KWARGS and v not in off)
    ignored += sorted(
        k for k in ("return_mm_token_type_ids", "return_text_replacement_offsets") if merged.get(k)
    )
    if ignored:
        raise ValueError(
            f"text option(s) {ignored} are not supported by SpatialVLAProcessor (its prompt is "
            "[<image> x N][<bos>][instruction][\\n][action suffix]); supported: "
            f"{list(HONOURED_TEXT_KWARGS)}"
        )
    if text_kw.get("truncation") not in off:
        raise ValueError(
            f"truncation={text_kw['truncation']!r} is not supported: truncating would cut the <image> tokens "
            "or the action suffix; shorten the instruction instead"
        )
    if text_kw.get("add_special_tokens"):
        raise ValueError("add_special_tokens=True is not supported: the prompt already holds its <bos>")
    if text_kw.get("padding") not in _PADDING and not hasattr(text_kw.get("padding"), "value"):
        raise ValueError(
            f"padding must be True / 'longest', 'max_length' or False / 'do_not_pad', got {text_kw['padding']!r}"
        )


def padded_length(rows: list[list[int]], suffix_len: int, text_kw: dict) -> int:
    """Row length L of the batch from the padding options (``padding``, ``max_length``,
    ``pad_to_multiple_of``); raises naming the sample when a row cannot fit."""
    padding = text_kw.get("padding")
    padding = _PADDING[getattr(padding, "value", padding)]
    lengths = [len(r) + suffix_len for r in rows]
    longest = max(lengths)
    max_length = text_kw.get("max_length")
    if max_length is not None and longest > max_length:
        i = int(np.argmax(lengths))
        raise ValueError(
            f"sample {i} has {longest} tokens (prompt + suffix), more than max_length={max_length}; a SpatialVLA "
            "prompt cannot be truncated (its <image> tokens and action suffix are fixed): raise max_length"
        )
    if padding == "max_length":
        if max_length is None:
            raise ValueError("padding='max_length' needs max_length")
        width = int(max_length)
    elif padding == "do_not_pad":
        if len(set(lengths)) > 1:
            raise ValueError(
                f"padding=False: the rows have different lengths {sorted(set(lengths))} and cannot form a "
                "batch; pad them (padding=True, the default)"
            )
        width = longest
    else:
        width = longest
    multiple = text_kw.get("pad_to_multiple_of")
    if multiple:
        width = int(math.ceil(width / multiple) * multiple)
    return width


def place_rows(
    rows: list[list[int]], suffix: np.ndarray | None, pad_value: int, left: bool, width: int | None = None
):
    """Pack variable-length prompt rows (+ a fixed-length suffix) into a padded (B, L) matrix.

    Args:
        rows: B prompt id lists.
        suffix: (B, S) ids appended after each prompt, or None.
        pad_value: fill value.
        left: pad on the left (True) or right.
        width: L (>= the longest row + S); None = the longest row + S.

    Returns:
        (out (B,L) int64, prompt_mask (B,L) bool, suffix_mask (B,L) bool)
    """
    lens = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    s = 0 if suffix is None else suffix.shape[1]
    total = lens + s
    if width is None:
        width = int(total.max()) if len(rows) else 0
    pos = np.arange(width)[None, :]
    start = (width - total)[:, None] if left else np.zeros_like(total)[:, None]
    prompt_mask = (pos >= start) & (pos < start + lens[:, None])
    suffix_mask = (pos >= start + lens[:, None]) & (pos < start + total[:, None])
    out = np.full((len(rows), width), pad_value, dtype=np.int64)
    out[prompt_mask] = np.fromiter(itertools.chain.from_iterable(rows), dtype=np.int64, count=int(lens.sum()))
    if suffix is not None:
        out[suffix_mask] = suffix.reshape(-1)
    return out, prompt_mask, suffix_mask


# ----------------------------------------------------------------------------------------------- several cameras
def _is_view_item(x, name: str) -> bool:
    """Whether ``x`` is one view's item (an image, a depth map, a K, a T) rather than a list of them."""
    if isinstance(x, (str, bytes, Image.Image)):
        return True
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return x.ndim <= (3 if name == "images" else 2)
    return False


def views_per_sample(x, name: str, camera_names: Sequence[str]) -> list[list]:
    """Several cameras' inputs -> B lists of V items in ``camera_names`` order.

    Accepted: ``[[view_0, ..., view_{V-1}], ...]`` (B x V, camera order), an array / tensor with the views on
    axis 1 (``(B, V, ...)``), or the named form ``{camera: B items or one array (B, ...)}`` (any key order).
    A sample with another number of views, a missing or unknown camera, or camera lists of different lengths
    raise ``ValueError`` naming them and the valid cameras.
    """
    names = list(camera_names)
    v = len(names)
    if isinstance(x, dict):
        unknown, missing = sorted(set(x) - set(names)), [c for c in names if c not in x]
        if unknown or missing:
            raise ValueError(
                f"`{name}` by camera: unknown camera(s) {unknown}, missing {missing}; this processor's cameras "
                f"are {names} (in this order)"
            )
        per_camera = [as_list(x[c], f"{name}[{c!r}]") for c in names]
        lengths = {c: len(items) for c, items in zip(names, per_camera)}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"`{name}` by camera: the cameras hold different numbers of samples {lengths}")
        return [list(views) for views in zip(*per_camera)]
    if isinstance(x, (np.ndarray, torch.Tensor)) and not _is_view_item(x, name):
        samples = [list(sample) for sample in x]
    else:
        samples = as_list(x, name)
        if all(_is_view_item(s, name) for s in samples):
            raise ValueError(
                f"`{name}`: this processor takes {v} camera views per sample ({names}); pass "
                f"[[{', '.join(names)}], ...] per sample, or {{camera: [...]}}"
            )
        samples = [list(s) if not _is_view_item(s, name) else [s] for s in samples]
    counts = [len(s) for s in samples]
    bad = [i for i, c in enumerate(counts) if c != v]
    if bad:
        raise ValueError(
            f"`{name}`: sample {bad[0]} has {counts[bad[0]]} view(s) but this processor takes {v} ({names}) in "
            f"every sample (view counts per sample: {counts}); a batch cannot mix view counts"
        )
    return samples


def flatten_views(per_sample: list[list]) -> list:
    """B lists of V items -> the B * V items, sample-major (sample 0's views, then sample 1's, ...)."""
    return [item for views in per_sample for item in views]


def extrinsic_batch(extrinsic: list, views: int) -> np.ndarray:
    """B * V ``T_robot_from_cam`` (4, 4) -> ``(B, V, 4, 4)`` float32 (``(B, 4, 4)`` for one view), each a
    finite rigid transform (``validation.rigid_problems``; ``ValueError`` naming the sample and view)."""
    from .validation import rigid_problems

    try:
        T = np.stack([np.asarray(to_numpy(t), dtype=np.float64) for t in extrinsic])
    except (TypeError, ValueError):
        raise TypeError("extrinsic must be numeric (4, 4) T_robot_from_cam per view") from None
    if T.shape[1:] != (4, 4):
        raise ValueError(f"extrinsic must be (4, 4) T_robot_from_cam per view, got {T.shape[1:]}")
    problem = rigid_problems(torch.from_numpy(T))
    if problem is not None:
        raise ValueError(f"extrinsic (samples x views, sample-major): {problem}")
    T = T.astype(np.float32)
    return T.reshape(-1, views, 4, 4) if views > 1 else T


def normalize_state(state, state_stats: list[dict], state_dim: int) -> np.ndarray:
    """Raw robot states ``(B, D)`` -> float32 ``2 (s - q01) / (q99 - q01) - 1`` per sample's statistics
    (``state_stats`` B ``"state"`` entries; a zero range maps to 0). Not clipped: a state outside the
    training range stays outside [-1, 1]. Wrong dimension or NaN / inf raise ``ValueError``."""
    from .validation import check_finite

    s = np.asarray(
        to_numpy(state) if not isinstance(state, list) else [to_numpy(x) for x in state], np.float64
    )
    b = len(state_stats)
    if s.ndim == 1 and b == 1:
        s = s[None]
    if s.shape != (b, state_dim):
        raise ValueError(
            f"state must be ({b}, {state_dim}) (one {state_dim}-D robot state per sample), got {s.shape}"
        )
    check_finite("state", s, axis_names=("sample", "dim"))
    q01 = np.array([st["q01"] for st in state_stats], np.float64)
    q99 = np.array([st["q99"] for st in state_stats], np.float64)
    span = q99 - q01
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(span > 0, 2.0 * (s - q01) / np.where(span > 0, span, 1.0) - 1.0, 0.0)
    return out.astype(np.float32)
