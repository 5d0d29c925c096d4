"""Per-frame SpatialVLA training samples over LeRobot v3 datasets: action chunks, mixture, augmentation.

Sample dict (numpy; the default collate turns arrays into tensors and strings into lists):

- ``image`` (H, W, 3) uint8 primary camera (native dataset resolution; the processor resizes to 224).
- ``depth_m`` (H, W) float32 metres (0 = invalid), when a depth feature is configured.
- ``intrinsic`` (3, 3) float32 in the pixels of ``image`` (after any crop), when K is known.
- ``instruction`` str, ``dataset_key`` str, ``intrinsics_key`` str, ``index`` int.
- ``actions`` (T, 7) float32 raw, ``actions_norm`` (T, 7) float32 (DESIGN.md section 4, see ``stats.normalize_actions``),
  ``action_mask`` (T,) bool.

Chunk padding rule: steps past the episode end repeat the episode's last action (LeRobot's index
clamping) and are masked (``action_mask`` False) so they never enter the loss; unmasked steps are the true
future actions. There is never any neutral-action substitution.

Determinism: every random draw of a sample comes from ``np.random.default_rng((seed, epoch, index))``
(mixture: ``(seed, position)``), so results do not depend on worker count, order or process.

Mixture resume: ``MixtureDataset`` is map-style; position ``p`` (an integer stream position) is mapped
deterministically to (dataset, frame) by ``(seed, p // block)`` blocks. ``MixtureSampler`` yields the
positions ``epoch * len + consumed ..`` in order (sharded by rank for DDP); ``load_state_dict({"epoch": e,
"consumed": n})`` with the number of samples already trained on continues the exact data order.

Workers: the DataLoader may fork (``num_workers > 0``): columns are converted to numpy in the parent,
videos are opened per decode call (no decoder threads cross a fork) and frames are converted with
``threads=1``. ``set_epoch`` must be called before the iterator is created (not with persistent workers).
Random (shuffled / mixture) access to long episodes is fastest with ``LeRobotDataset(root,
cache_episodes=0)`` (single-frame seeks; see ``bench/bench_data.py``). The default collate needs the same
image size and the same optional keys (depth_m, intrinsic) across mixed datasets; otherwise use a collate
that keeps images as lists (the processor resizes them).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from PIL import Image

from ..conventions import ACTION_DIM, ACTION_DIM_NAMES
from ..ego3d import (
    intrinsics_valid,
    median_depth_plane,
    random_resized_crop_intrinsics,
    scale_intrinsics,
    validate_intrinsics,
)
from ..lerobot_io import LeRobotDataset
from ..lerobot_io.layout import NUMERIC_DTYPES
from ..validation import (
    check_statistics,
    describe,
    describe_rigid_problem,
    positive_int,
    rigid_transforms_valid,
)
from .stats import compute_statistics, normalize_actions, state_column

_VISUAL = ("video", "image")
_NUMERIC = NUMERIC_DTYPES


# ---------------------------------------------------------------------------------------------- intrinsics
def crop_resize_intrinsics(
    K: np.ndarray, box: tuple[int, int, int, int], out_hw: tuple[int, int]
) -> np.ndarray:
    """K (3,3) of an image cropped to ``box`` = (top, left, height, width) pixels (``conventions.CROP_BOX_ORDER``)
    and resized to ``out_hw``.

    Delegates to ``ego3d.random_resized_crop_intrinsics`` (continuous pixel convention: a crop shifts the
    principal point, a resize scales rows 0 and 1), which matches PIL's box resampling used here.
    """
    K = np.asarray(K, dtype=np.float32)
    return np.asarray(random_resized_crop_intrinsics(K, tuple(box), out_hw), dtype=np.float32)


def fixed_intrinsic(spec: Any, image_hw: tuple[int, int], key: str | None = None) -> np.ndarray:
    """(3,3) float32 K in ``image_hw`` pixels from a 3x3 array (already in those pixels), an
    ``intrinsics.json`` entry {"intrinsic": 3x3, "height", "width"} (rescaled to ``image_hw``) or a whole
    ``intrinsics.json`` table {key: entry} (entry ``key``, else ``"default"``)."""
    if isinstance(spec, Mapping) and "intrinsic" not in spec:
        if key in spec:
            spec = spec[key]
        elif "default" in spec:
            spec = spec["default"]
        else:
            raise KeyError(f"intrinsics table has no entry {key!r} and no 'default'; keys: {sorted(spec)}")
    if isinstance(spec, Mapping):
        missing = {"intrinsic", "height", "width"} - set(spec)
        if missing:
            raise ValueError(
                f"intrinsics entry {key!r} lacks {sorted(missing)}: need {{intrinsic: 3x3, height, width}}"
            )
        K = validate_intrinsics(np.asarray(spec["intrinsic"], dtype=np.float32), spec["height"], spec["width"],
                                name=f"intrinsics entry {key!r}")  # fmt: skip
        sh, sw = float(spec["height"]), float(spec["width"])
        h, w = image_hw
        if (sh, sw) != (h, w):
            K = np.asarray(scale_intrinsics(K, (sh, sw), (h, w)), dtype=np.float32)
        return K
    try:
        K = np.asarray(spec, dtype=np.float32)
    except (TypeError, ValueError):
        raise TypeError(
            f"intrinsic must be a 3x3 matrix or an intrinsics.json entry, got {describe(spec)}"
        ) from None
    if K.shape != (3, 3):
        raise ValueError(f"intrinsic must be 3x3, got {K.shape}")
    return validate_intrinsics(K, image_hw[0], image_hw[1], name="intrinsic")


# ---------------------------------------------------------------------------------------------- augmentation
@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (DESIGN.md section 9): random-resized crop + colour jitter (dlimp/TF semantics).

    crop_scale: crop area fraction; crop_ratio: crop aspect w/h relative to the image's (1 keeps the
    image's aspect, so cropping at native resolution and then squashing to 224x224 in the processor equals
    the released order: squash to 224x224, then a square crop); brightness:
    additive delta bound on [0,1] pixels; contrast/saturation: multiplicative ranges; hue: shift bound
    in fractions of the hue circle; depth_dropout: probability that a sample's depth map becomes the
    plane at its median depth (``ego3d.median_depth_plane``, the evaluation's ``--blank-depth``), so the
    policy must also find targets from colour; depth_dropout_tasks: the instructions (LeRobot task
    strings) whose samples it applies to (empty: every sample).
    """

    crop_scale: float = 0.9
    crop_ratio: float = 1.0
    brightness: float = 0.2
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05
    crop: bool = True
    color: bool = True
    depth_dropout: float = 0.0
    depth_dropout_tasks: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.depth_dropout < 1.0:
            raise ValueError(
                f"depth_dropout is a probability in [0, 1) (1 would never train on depth), got {self.depth_dropout}"
            )
        if isinstance(self.depth_dropout_tasks, str):
            raise TypeError(
                f"depth_dropout_tasks is a sequence of instructions, got the string {self.depth_dropout_tasks!r}"
            )
        object.__setattr__(self, "depth_dropout_tasks", tuple(self.depth_dropout_tasks))
        if self.depth_dropout_tasks and not self.depth_dropout:
            raise ValueError(
                f"depth_dropout_tasks {list(self.depth_dropout_tasks)} names where depth dropout applies, but "
                "depth_dropout is 0: give a probability in (0, 1)"
            )


def sample_crop_box(
    rng: np.random.Generator, image_hw: tuple[int, int], scale: float, ratio: float
) -> tuple[int, int, int, int]:
    """Random crop (top, left, height, width) pixels with area ``scale * H * W`` and aspect ``ratio`` (x the
    image's)."""
    h_img, w_img = image_hw
    area = scale * h_img * w_img
    aspect = ratio * w_img / h_img
    w = min(w_img, max(1, int(round(math.sqrt(area * aspect)))))
    h = min(h_img, max(1, int(round(math.sqrt(area / aspect)))))
    left = int(rng.integers(0, w_img - w + 1))
    top = int(rng.integers(0, h_img - h + 1))
    return top, left, h, w


def resized_crop(array: np.ndarray, box: tuple[int, int, int, int], nearest: bool = False) -> np.ndarray:
    """Crop ``box`` = (top, left, height, width) pixels of an (H,W,3) uint8 image (bilinear) or an (H,W) float32
    map (nearest, so depth edges are not blended) and resize back to (H, W)."""
    top, left, h, w = box
    h_img, w_img = array.shape[:2]
    if array.ndim == 2:
        img = Image.fromarray(np.ascontiguousarray(array, dtype=np.float32), mode="F")
    else:
        img = Image.fromarray(np.ascontiguousarray(array))
    resample = Image.Resampling.NEAREST if nearest else Image.Resampling.BILINEAR
    out = img.resize((w_img, h_img), resample=resample, box=(left, top, left + w, top + h))
    return np.array(out, dtype=array.dtype)


def _frac(x: np.ndarray) -> np.ndarray:
    """x mod 1 (``np.floor`` is much faster than float ``%``)."""
    return x - np.floor(x)


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """Channel-first (3, ...) float RGB in [0,1] -> (3, ...) HSV in [0,1] (hue as a fraction of the circle)."""
    r, g, b = rgb[0], rgb[1], rgb[2]
    one = rgb.dtype.type(1)
    maxc = np.maximum(np.maximum(r, g), b)
    minc = np.minimum(np.minimum(r, g), b)
    delta = maxc - minc
    inv_d = one / np.maximum(delta, rgb.dtype.type(1e-12))
    h = np.where(maxc == r, (g - b) * inv_d, np.where(maxc == g, (b - r) * inv_d + 2, (r - g) * inv_d + 4))
    h = _frac(h / 6) * (delta > 0)
    s = delta / np.maximum(maxc, rgb.dtype.type(1e-12))
    return np.stack([h, s, maxc])


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """Inverse of ``rgb_to_hsv`` (channel-first): c_n = v - v s clip(min(k, 4 - k), 0, 1), k = (n + 6h) mod 6."""
    h6, s, v = hsv[0] * 6, hsv[1], hsv[2]
    vs = v * s
    out = []
    for n in (5, 3, 1):
        k = h6 + n
        k = k - 6 * np.floor(k / 6)
        out.append(v - vs * np.clip(np.minimum(k, 4 - k), 0, 1))
    return np.stack(out)


def color_jitter(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness (additive), contrast (around the per-channel mean), saturation and hue (HSV), in this
    order, each clipped to [0, 1] (TF / dlimp semantics); (H,W,3) uint8 -> (H,W,3) uint8."""
    x = np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32) / np.float32(255)  # (3,H,W)
    x = np.clip(x + np.float32(rng.uniform(-cfg.brightness, cfg.brightness)), 0, 1)
    mean = x.mean(axis=(1, 2), keepdims=True)
    x = np.clip((x - mean) * np.float32(rng.uniform(*cfg.contrast)) + mean, 0, 1)
    hsv = rgb_to_hsv(x)
    hsv[1] = np.clip(hsv[1] * np.float32(rng.uniform(*cfg.saturation)), 0, 1)
    hsv[0] = _frac(hsv[0] + np.float32(rng.uniform(-cfg.hue, cfg.hue)))
    x = np.clip(hsv_to_rgb(hsv), 0, 1)
    return np.round(x * 255).astype(np.uint8).transpose(1, 2, 0).copy()


def _augment_view(
    image: np.ndarray,
    depth_m: np.ndarray | None,
    K: np.ndarray | None,
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, tuple[int, int, int, int] | None]:
    """One camera's crop (image, depth_m, K consistently) then colour jitter (image).

    image (H,W,3) uint8; depth_m (H,W) float32 metres or None; K (3,3) in image pixels or None. Returns
    (image, depth_m, K, crop box (top, left, height, width) pixels or None without crop); draws the crop box
    first, then the jitter.
    """
    box = None
    if cfg.crop:
        box = sample_crop_box(rng, image.shape[:2], cfg.crop_scale, cfg.crop_ratio)
        hw = image.shape[:2]
        image = resized_crop(image, box)
        depth_m = None if depth_m is None else resized_crop(depth_m, box, nearest=True)
        K = None if K is None else crop_resize_intrinsics(K, box, hw)
    if cfg.color:
        image = color_jitter(image, rng, cfg)
    return image, depth_m, K, box


def _drop_depth(sample: Mapping[str, Any], rng: np.random.Generator, cfg: AugmentConfig) -> bool:
    """Whether this sample's depth becomes its median plane. Drawn last and only when enabled: the crop and
    jitter draws, and runs without dropout, stay as they were; drawn for every sample even where the task is
    excluded, so a task filter changes no other sample's draws."""
    drop_depth = cfg.depth_dropout > 0 and rng.random() < cfg.depth_dropout
    if cfg.depth_dropout_tasks and sample.get("instruction") not in cfg.depth_dropout_tasks:
        drop_depth = False
    return bool(drop_depth)


def augment_sample(sample: dict[str, Any], rng: np.random.Generator, cfg: AugmentConfig) -> dict[str, Any]:
    """Apply crop (image, depth, intrinsic consistently), colour jitter (image) and depth dropout (depth) in
    place.

    One camera (``image``): one crop box (``crop_box`` (4,) int64). Several cameras (``images`` list): every
    view draws its own crop box and jitter, in camera order (``crop_boxes`` (V, 4) int64), its ``depths_m``
    / ``intrinsics`` entry following its crop; depth dropout is one draw per sample that turns every view's
    depth into that view's own median plane (the policy then sees no depth shape in any camera).
    """
    if "images" in sample:
        return _augment_views(sample, rng, cfg)
    image, depth_m, K, box = _augment_view(
        sample["image"], sample.get("depth_m"), sample.get("intrinsic"), rng, cfg
    )
    sample["image"] = image
    if depth_m is not None:
        sample["depth_m"] = depth_m
    if K is not None:
        sample["intrinsic"] = K
    if box is not None:
        sample["crop_box"] = np.asarray(box, dtype=np.int64)
    if _drop_depth(sample, rng, cfg) and "depth_m" in sample:
        sample["depth_m"] = median_depth_plane(sample["depth_m"])
    return sample


def _augment_views(sample: dict[str, Any], rng: np.random.Generator, cfg: AugmentConfig) -> dict[str, Any]:
    """``augment_sample`` of a several-camera sample (lists ``images``, ``depths_m``, ``intrinsics``)."""
    num_views = len(sample["images"])
    depths = sample.get("depths_m") or [None] * num_views
    Ks = sample.get("intrinsics") or [None] * num_views
    views = [_augment_view(sample["images"][v], depths[v], Ks[v], rng, cfg) for v in range(num_views)]
    sample["images"] = [view[0] for view in views]
    if "depths_m" in sample:
        sample["depths_m"] = [view[1] for view in views]
    if "intrinsics" in sample:
        sample["intrinsics"] = [view[2] for view in views]
    if cfg.crop:
        sample["crop_boxes"] = np.asarray([view[3] for view in views], dtype=np.int64).reshape(num_views, 4)
    if _drop_depth(sample, rng, cfg) and "depths_m" in sample:
        sample["depths_m"] = [median_depth_plane(d) for d in sample["depths_m"]]
    return sample


#: prefix of LeRobot camera features; a camera's name is the rest of its key
CAMERA_PREFIX = "observation.images."


def camera_name(key: str) -> str:
    """Camera name of an image feature: the part after ``observation.images.``, else the key itself."""
    return (
        key[len(CAMERA_PREFIX) :] if key.startswith(CAMERA_PREFIX) and len(key) > len(CAMERA_PREFIX) else key
    )


def check_camera_options(
    camera_option: str,
    cameras: Sequence[str] | None,
    per_camera: Mapping[str, Sequence[str] | None],
    one_camera: Mapping[str, Any],
    several_cameras_need: Mapping[str, str] | None = None,
    may_repeat: Collection[str] = (),
) -> None:
    """The rules of the several-camera options of one front end; every message names that front end's options.

    Args:
        camera_option: the option listing the cameras (``--camera_keys``, ``--policy.image_keys``).
        cameras: its value: V image features in camera order, or None (not given: the one-camera layout).
        per_camera: {option: None (not given) or V feature names, one per camera in camera order}, e.g. the
            depth, K (3x3 in the camera's pixels) and T_robot_from_cam features.
        one_camera: {option: value} of the one-camera options that ``camera_option`` replaces (None: not given).
        several_cameras_need: {per-camera option: what it holds} of the options that two or more cameras must
            give (the front end has no default for them); None: none.
        may_repeat: per-camera options whose features may serve several cameras (one K feature for
            identical cameras); a feature repeated in any other list is refused.

    Raises:
        ValueError: a list that is not feature names; per-camera lists without the cameras; the cameras with
            one-camera options; no camera; a feature named twice in one list; two cameras of one name
            (``camera_name``); a per-camera list without one entry per camera; a needed option missing.
    """
    lists = {camera_option: cameras, **per_camera}
    for option, values in lists.items():
        feature_list(option, values)
    given = {option: list(v) for option, v in per_camera.items() if v is not None}
    if cameras is None:
        if given:
            raise ValueError(
                f"{', '.join(given)} list one feature per camera of {camera_option}, which is not given; for "
                f"one camera use {', '.join(one_camera)}"
            )
        return
    cameras = list(cameras)
    if not cameras:
        raise ValueError(f"{camera_option} is empty: give the image features, in camera order")
    mixed = [option for option, value in one_camera.items() if value is not None]
    if mixed:
        raise ValueError(
            f"{camera_option} {cameras} takes its cameras' features as {', '.join(per_camera)} (one per "
            f"camera); drop the one-camera options {mixed}"
        )
    for option, values in {camera_option: cameras, **given}.items():
        if option in may_repeat:
            continue
        repeated = sorted({v for v in values if values.count(v) > 1})
        if repeated:
            raise ValueError(f"{option} names {repeated} more than once: {values}; each camera has its own")
    _check_camera_names(camera_option, cameras)
    for option, values in given.items():
        if len(values) != len(cameras):
            raise ValueError(
                f"{option} has {len(values)} entries {values} for the {len(cameras)} {camera_option} {cameras}: "
                "give one per camera, in camera order"
            )
    missing = {o: what for o, what in (several_cameras_need or {}).items() if o not in given}
    if len(cameras) > 1 and missing:
        needs = "; ".join(f"{option} ({what})" for option, what in missing.items())
        raise ValueError(f"{camera_option} {cameras}: several cameras need {needs}")


def feature_list(
    option: str, values: Sequence[str] | None, error: type[Exception] = ValueError, example: str | None = None
) -> list[str] | None:
    """``values`` as a list of non-empty feature names in camera order (None stays None); a bare string or
    any other non-list raises ``error`` naming ``option`` (``example``: how that front end writes a list)."""
    if values is None:
        return None
    if isinstance(values, str) or not isinstance(values, (list, tuple)):
        how = f" (e.g. {example})" if example else ""
        raise error(f"{option} is a list of feature names, one per camera{how}, got {values!r}")
    bad = [v for v in values if not isinstance(v, str) or not v]
    if bad:
        raise error(f"{option} must hold non-empty feature names, got {bad} in {list(values)}")
    return list(values)


def _check_camera_names(camera_option: str, cameras: list[str]) -> None:
    """Every camera of ``cameras`` (image features) has its own ``camera_name``."""
    names = [camera_name(k) for k in cameras]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise ValueError(
            f"{camera_option} {cameras} give the camera names {names} (the part after {CAMERA_PREFIX!r}); "
            f"{clash} repeat: every camera needs its own name"
        )


# ---------------------------------------------------------------------------------------------- frame dataset
class SpatialVLAFrameDataset(torch.utils.data.Dataset):
    """Per-frame samples with T-step action chunks over one LeRobot dataset.

    Args:
        dataset: a ``LeRobotDataset`` or its root.
        statistics: released-format statistics of this dataset, or a {dataset_key: statistics} mapping
            (computed from the dataset when None).
        dataset_key: name of the dataset (statistics / un-normalisation key).
        image_key: video/image feature of the primary camera (default: the first video / image feature
            that is not a depth map; a LeRobot depth video is never the camera).
        depth_key: optional depth feature: a LeRobot depth video (``is_depth_map``, dequantised to metres,
            code 0 = invalid), or a 2-D column of uint16 millimetres (0 invalid) or float metres.
        intrinsic_feature: optional per-frame K in image pixels: a (3,3) float feature or a flat (9,)
            row-major one (``docs/LEROBOT_FORMAT.md``, "Intrinsics").
        intrinsic: fixed K: (3,3) in image pixels, an ``intrinsics.json`` entry (rescaled to the image) or
            the whole ``intrinsics.json`` table (entry ``intrinsics_key``, else "default").
        intrinsics_key: key of this dataset in the intrinsics table (default ``dataset_key``); also
            returned per sample for the processor.
        camera_keys: several cameras instead of ``image_key`` (give one of the two): image features in
            camera order; a camera's name is the part of its key after ``observation.images.``.
        depth_keys / intrinsic_features / extrinsic_features: None or one feature per camera, in camera
            order: depth as ``depth_key``, K as ``intrinsic_feature``, and T_robot_from_cam (camera axes
            OpenCV's: x right, y down, z forward; metres) as a float [16] row-major or [4, 4] feature, every
            frame a rigid transform.
        state_key: optional (D,) robot-state feature (proprioception), returned raw as ``state``; its
            statistics are ``statistics["state"]``.
        action_key: the (7,) action feature. horizon: chunk length T.
        train: apply ``augment`` (default ``AugmentConfig()``) when True. seed: augmentation seed.
        preload_frames: decode every episode of the camera(s) once into memory (H*W*3 bytes per frame and
            camera) so samples never touch the video decoder (shuffled access to a small dataset: several x
            faster).
        frame_cache_dir: with ``preload_frames``, keep the decoded frames and the depth columns as
            memory-mapped files in this folder (``LeRobotDataset.preload``): processes that preload the same
            dataset share one copy.
        allow_implausible_depth: accept a depth feature whose median valid depth (over 64 frames spread
            over the dataset) lies outside 1 cm .. 20 m; refused by default as a unit mistake
            (``LeRobotDataset.check_depth``).

    Samples with ``camera_keys`` hold, instead of ``image`` / ``depth_m`` / ``intrinsic``: ``images`` list of
    V (H,W,3) uint8, ``depths_m`` list of V (H,W) float32 metres, ``intrinsics`` list of V (3,3) float32,
    ``extrinsics`` list of V (4,4) float32 T_robot_from_cam, ``camera_names`` list of V str. With
    ``state_key`` every sample holds ``state`` (D,) float32 raw.
    """

    def __init__(
        self,
        dataset: LeRobotDataset | str | os.PathLike,
        statistics: Mapping[str, Any] | None = None,
        dataset_key: str | None = None,
        image_key: str | None = None,
        depth_key: str | None = None,
        intrinsic_feature: str | None = None,
        intrinsic: Any = None,
        intrinsics_key: str | None = None,
        action_key: str = "action",
        horizon: int = 4,
        train: bool = False,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        preload_frames: bool = False,
        frame_cache_dir: str | os.PathLike | None = None,
        allow_implausible_depth: bool = False,
        camera_keys: Sequence[str] | None = None,
        depth_keys: Sequence[str] | None = None,
        intrinsic_features: Sequence[str] | None = None,
        extrinsic_features: Sequence[str] | None = None,
        state_key: str | None = None,
    ) -> None:
        if frame_cache_dir is not None and not preload_frames:
            raise ValueError("frame_cache_dir keeps preloaded frames: give preload_frames=True with it")
        self.ds = dataset if isinstance(dataset, LeRobotDataset) else LeRobotDataset(dataset)
        self.dataset_key = dataset_key or self.ds.root.name
        self.intrinsics_key = intrinsics_key or self.dataset_key
        self._set_views(
            image_key, depth_key, intrinsic_feature, intrinsic,
            camera_keys, depth_keys, intrinsic_features, extrinsic_features,
        )  # fmt: skip
        if self.camera_keys is None:
            self._check_features(self.image_key, depth_key, intrinsic_feature, action_key)
        else:
            self._check_view_features(action_key)
        self.depth_key = depth_key
        self.intrinsic_feature = intrinsic_feature
        self.action_key = action_key
        self.state_key = state_key
        self.horizon = positive_int("horizon", horizon)
        self.train = train
        self.augment = augment or AugmentConfig()
        self.seed = int(seed)
        self.epoch = 0
        if statistics is not None and not isinstance(statistics, Mapping):
            raise TypeError(f"statistics must be a dict, got {describe(statistics)}")
        if statistics is not None and "action" not in statistics:  # a {key: statistics} file
            if self.dataset_key not in statistics:
                raise KeyError(
                    f"statistics has no entry for dataset_key {self.dataset_key!r}; keys: {sorted(statistics)}"
                )
            statistics = statistics[self.dataset_key]
        self.statistics = (
            dict(statistics)
            if statistics is not None
            else compute_statistics(self.ds, action_key, state_key=state_key)
        )
        check_statistics(self.dataset_key, self.statistics)
        self.fixed_K = None
        if intrinsic is not None:
            image_hw = tuple(self.ds.features[self.image_key]["shape"][:2])
            self.fixed_K = fixed_intrinsic(intrinsic, image_hw, self.intrinsics_key)
        # Convert the needed columns now (main process) so fork workers never call into pyarrow.
        self.actions = self.ds.column(action_key).astype(np.float32).reshape(len(self.ds), -1)
        self.ds.check_finite(action_key, self.actions)
        self.actions_norm = normalize_actions(self.actions, self.statistics["action"])
        self.states = None if state_key is None else self._state_column(state_key)
        depth_features = [depth_key] if self.camera_keys is None else list(self.depth_keys or [])
        if preload_frames:  # before the columns are read, so a depth column is mapped, not copied
            self._preload(depth_features, frame_cache_dir)
        K_features = [intrinsic_feature] if self.camera_keys is None else list(self.intrinsic_features or [])
        T_features = list(self.extrinsic_features or [])
        for key in (*depth_features, *K_features, *T_features, "task_index", "episode_index"):
            if key is not None and key not in self.ds.depth_keys:
                self.ds.column(key)
        for key in K_features:
            if key is not None:
                self._check_intrinsic_column(key)
        for key in T_features:
            self._check_extrinsic_column(key)
        for key in depth_features:
            if key is not None:
                self.ds.check_depth(key, allow_implausible=allow_implausible_depth)

    # ------------------------------------------------------------------ configuration
    def _set_views(
        self, image_key, depth_key, intrinsic_feature, intrinsic,
        camera_keys, depth_keys, intrinsic_features, extrinsic_features,
    ) -> None:  # fmt: skip
        """The camera layout: one camera (``image_key`` & co.) or several (``camera_keys`` & co.); the two
        sets of options never mix, and every per-camera list has one entry per camera."""
        self.camera_keys = feature_list("camera_keys", camera_keys, TypeError)
        self.depth_keys = feature_list("depth_keys", depth_keys, TypeError)
        self.intrinsic_features = feature_list("intrinsic_features", intrinsic_features, TypeError)
        self.extrinsic_features = feature_list("extrinsic_features", extrinsic_features, TypeError)
        per_camera = {
            "depth_keys": self.depth_keys,
            "intrinsic_features": self.intrinsic_features,
            "extrinsic_features": self.extrinsic_features,
        }
        if self.camera_keys is not None and not self.camera_keys:
            raise ValueError(f"camera_keys is empty; cameras of {self.ds.root}: {self.ds.camera_keys}")
        one_camera = {"image_key": image_key, "depth_key": depth_key, "intrinsic_feature": intrinsic_feature,
                      "intrinsic": intrinsic}  # fmt: skip
        check_camera_options(
            "camera_keys", self.camera_keys, per_camera, one_camera, may_repeat=("intrinsic_features",)
        )
        if self.camera_keys is None:
            self.camera_names = None
            self.image_key = image_key or (self.ds.camera_keys[0] if self.ds.camera_keys else None)
            if self.image_key is None:
                raise ValueError(
                    f"the dataset {self.ds.root} has no video/image feature; features: {list(self.ds.features)}"
                )
            return
        self.camera_names = [camera_name(k) for k in self.camera_keys]  # distinct: check_camera_options
        self.image_key = None

    @property
    def num_views(self) -> int:
        """Cameras per sample (1 for the ``image_key`` layout)."""
        return 1 if self.camera_keys is None else len(self.camera_keys)

    @property
    def state_dim(self) -> int:
        """D of the ``state`` feature (0 without ``state_key``)."""
        return 0 if self.states is None else int(self.states.shape[1])

    # ------------------------------------------------------------------ feature checks
    def _check_camera_key(self, key: str, what: str, depth_option: str) -> None:
        """``key`` is a colour camera (video / image feature, not a depth map)."""
        ds = self.ds
        ds._check_key(key, kinds=_VISUAL, what=what)
        if key in ds.depth_keys:
            raise ValueError(
                f"{what} {key!r} is a depth map video (is_depth_map); give it as {depth_option} and choose "
                f"a camera: {ds.camera_keys}"
            )

    def _check_action_key(self, action_key: str) -> None:
        ds, features = self.ds, self.ds.features
        ds._check_key(action_key, kinds=_NUMERIC, what="action_key")
        shape = list(features[action_key]["shape"])
        if shape != [ACTION_DIM]:
            raise ValueError(
                f"action_key {action_key!r} has shape {shape}; SpatialVLA needs {ACTION_DIM}-D actions "
                f"({', '.join(ACTION_DIM_NAMES)})"
            )

    def _check_depth_key(self, depth_key: str, what: str) -> None:
        """``depth_key`` is a depth video or a 2-D numeric map."""
        ds, features = self.ds, self.ds.features
        if depth_key in ds.depth_keys:
            return
        maps = ds.depth_keys + [
            k for k, f in features.items() if f["dtype"] in _NUMERIC and len(f["shape"]) == 2
        ]
        if depth_key in features and features[depth_key]["dtype"] in _VISUAL:
            raise ValueError(
                f"{what} {depth_key!r} is a {features[depth_key]['dtype']} feature without is_depth_map (a "
                f"colour camera); depth features: {maps}"
            )
        ds._check_key(depth_key, kinds=(*_NUMERIC, "video"), what=what)
        if len(features[depth_key]["shape"]) != 2:
            raise ValueError(
                f"{what} {depth_key!r} has shape {features[depth_key]['shape']}, expected a 2-D (H, W) "
                f"map or a depth video; depth features: {maps}"
            )

    def _check_intrinsic_key(self, key: str, what: str) -> None:
        features = self.ds.features
        self.ds._check_key(key, kinds=_NUMERIC, what=what)
        if list(features[key]["shape"]) not in ([3, 3], [9]):
            raise ValueError(
                f"{what} {key!r} has shape {features[key]['shape']}, expected [3, 3] or a flat row-major [9]"
            )

    def _check_features(self, image_key, depth_key, intrinsic_feature, action_key) -> None:
        """Each configured feature exists with a usable dtype and shape (errors list the candidates)."""
        self._check_camera_key(image_key, "image_key", "--depth_key")
        self._check_action_key(action_key)
        if depth_key is not None:
            self._check_depth_key(depth_key, "depth_key")
        if intrinsic_feature is not None:
            self._check_intrinsic_key(intrinsic_feature, "intrinsic_feature")

    def _check_view_features(self, action_key: str) -> None:
        """The ``camera_keys`` layout: every camera, depth, K and extrinsic feature exists with a usable dtype
        and shape, and each camera's depth map has the camera's size."""
        features = self.ds.features
        for key in self.camera_keys:
            self._check_camera_key(key, "camera_keys entry", "one of --depth_keys")
        self._check_action_key(action_key)
        for camera, key in zip(self.camera_keys, self.depth_keys or []):
            self._check_depth_key(key, "depth_keys entry")
            image_hw, depth_hw = list(features[camera]["shape"][:2]), list(features[key]["shape"][:2])
            if image_hw != depth_hw:
                raise ValueError(
                    f"depth_keys entry {key!r} is {depth_hw[0]}x{depth_hw[1]} but its camera {camera!r} is "
                    f"{image_hw[0]}x{image_hw[1]}: a camera's depth map must have its image's size"
                )
        for key in self.intrinsic_features or []:
            self._check_intrinsic_key(key, "intrinsic_features entry")
        for key in self.extrinsic_features or []:
            self.ds._check_key(key, kinds=_NUMERIC, what="extrinsic_features entry")
            if list(features[key]["shape"]) not in ([4, 4], [16]):
                raise ValueError(
                    f"extrinsic_features entry {key!r} has shape {features[key]['shape']}, expected a flat "
                    "row-major [16] or [4, 4] T_robot_from_cam"
                )

    def _state_column(self, key: str) -> np.ndarray:
        """(N, D) float32 raw states, finite, with statistics["state"] of the same D."""
        states = state_column(self.ds, key).astype(np.float32)
        state_stats = self.statistics.get("state")
        if not isinstance(state_stats, Mapping) or not {"q01", "q99"} <= set(state_stats):
            raise ValueError(
                f"statistics of {self.dataset_key!r} have no 'state' entry with q01/q99 (keys: "
                f"{sorted(self.statistics)}) while state_key {key!r} is given: compute them with "
                f"spatialvla-stats --state_key {key}"
            )
        for field in ("q01", "q99"):
            dim = np.asarray(state_stats[field]).size
            if dim != states.shape[1]:
                raise ValueError(
                    f"statistics[{self.dataset_key!r}]['state'][{field!r}] has {dim} values but state_key "
                    f"{key!r} has {states.shape[1]} dimensions: the statistics belong to another state feature"
                )
        return states

    def _check_intrinsic_column(self, key: str, image_hw: tuple[int, int] | None = None) -> None:
        """Every frame's K valid (vectorised); the error names the first bad frame's file, episode, frame."""
        K = np.asarray(self.ds.column(key), dtype=np.float64).reshape(-1, 3, 3)
        ok = intrinsics_valid(K)  # the one pinhole rule (ego3d)
        if not ok.all():
            first = int(np.argmax(~ok))
            try:
                validate_intrinsics(K[first], name=f"{key!r} at {self.ds.locate(first)}")
            except ValueError as err:
                raise ValueError(f"{err} ({int((~ok).sum())} bad frame(s) in {self.ds.root})") from None

    def _check_extrinsic_column(self, key: str) -> None:
        """Every frame's T_robot_from_cam finite and rigid (vectorised); the error names the first bad frame."""
        T = np.asarray(self.ds.column(key), dtype=np.float64).reshape(len(self.ds), 16)
        self.ds.check_finite(key, T)
        ok = rigid_transforms_valid(T.reshape(-1, 4, 4))
        if not ok.all():
            first = int(np.argmax(~ok))
            raise ValueError(
                f"extrinsic feature {key!r} at {self.ds.locate(first)} is not a rigid transform "
                f"T_robot_from_cam: {describe_rigid_problem(T[first])} ({int((~ok).sum())} bad frame(s) in "
                f"{self.ds.root}; a [16] feature is the row-major 4x4 matrix)"
            )

    def _preload(self, depth_features: list, cache_dir: str | os.PathLike | None) -> None:
        """Decode all frames of the camera(s) (and depth videos) once (``LeRobotDataset.preload``); with
        ``cache_dir`` the frames and the depth columns are memory-mapped files shared between processes."""
        image_keys = [self.image_key] if self.camera_keys is None else self.camera_keys
        video = [
            k
            for k in (*image_keys, *depth_features)
            if k is not None and self.ds.features[k]["dtype"] == "video"
        ]
        columns = [k for k in depth_features if k is not None and k not in video]
        self.ds.preload(video, column_keys=columns, cache_dir=cache_dir)

    # ------------------------------------------------------------------ samples
    def __len__(self) -> int:
        return len(self.ds)

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the augmentation seed (set before the DataLoader iterator forks its workers)."""
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> dict[str, Any]:
        n = len(self)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index must be an integer frame index, got {describe(index)}")
        index = int(index) + n if int(index) < 0 else int(index)  # Python semantics: -1 = the last frame
        if not 0 <= index < n:
            raise IndexError(f"frame index out of range for {n} frames of {self.dataset_key!r}")
        return self.sample(index, (self.seed, self.epoch, index))

    def sample(self, index: int, rng_key: Sequence[int]) -> dict[str, Any]:
        """Sample of global frame ``index``; augmentation draws from ``default_rng(rng_key)``."""
        idx, mask = self.ds.chunk_indices(index, self.horizon)
        out: dict[str, Any] = {}
        if self.camera_keys is None:
            out["image"] = np.array(self.ds.get_value(self.image_key, index), dtype=np.uint8)
        else:
            out.update(self._view_values(index))
        out.update({
            "instruction": self.ds.task_of(index),
            "actions": self.actions[idx],
            "actions_norm": self.actions_norm[idx],
            "action_mask": mask,
            "dataset_key": self.dataset_key,
            "intrinsics_key": self.intrinsics_key,
            "index": index,
        })  # fmt: skip
        if self.depth_key is not None:  # metres, 0 = invalid (depth video, uint16 mm or float metres)
            out["depth_m"] = self.ds.depth_m(self.depth_key, index)
        if self.intrinsic_feature is not None:
            K = self.ds.column(self.intrinsic_feature)[index]
            out["intrinsic"] = np.array(K, dtype=np.float32).reshape(3, 3)
        elif self.fixed_K is not None:
            out["intrinsic"] = self.fixed_K.copy()
        if self.states is not None:
            out["state"] = self.states[index].copy()
        if self.train:
            augment_sample(out, np.random.default_rng(list(rng_key)), self.augment)
        return out

    def _view_values(self, index: int) -> dict[str, Any]:
        """The per-camera lists of frame ``index`` (``camera_keys`` layout), in camera order."""
        ds = self.ds
        out: dict[str, Any] = {
            "images": [np.array(ds.get_value(k, index), dtype=np.uint8) for k in self.camera_keys],
            "camera_names": list(self.camera_names),
        }
        if self.depth_keys is not None:
            out["depths_m"] = [ds.depth_m(k, index) for k in self.depth_keys]
        if self.intrinsic_features is not None:
            out["intrinsics"] = [
                np.array(ds.column(k)[index], dtype=np.float32).reshape(3, 3) for k in self.intrinsic_features
            ]
        if self.extrinsic_features is not None:
            out["extrinsics"] = [
                np.array(ds.column(k)[index], dtype=np.float32).reshape(4, 4) for k in self.extrinsic_features
            ]
        return out


# ---------------------------------------------------------------------------------------------- mixture
def load_mixture_weights(
    spec: Mapping[str, Any] | Sequence[Any], name: str | None = None
) -> dict[str, float]:
    """Weights {key: w} from ``pretrain_mixture.json``-style content ({name: [[key, w], ...]}), a flat
    {key: w} or pairs.

    A file with several mixtures needs ``name`` (``ValueError`` listing them; non-list entries such as a
    ``"note"`` string are not mixtures); an unknown ``name`` raises ``KeyError`` listing them. Weights must
    be finite and >= 0, at least one > 0, each key once.
    """
    if isinstance(spec, Mapping):
        if (
            name is None
            and spec
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in spec.values())
        ):
            return _checked_weights(list(spec.items()), "the mixture")
        mixtures = [k for k, v in spec.items() if isinstance(v, (list, tuple))]
        if name is None:
            if len(mixtures) != 1:
                raise ValueError(
                    f"the mixture file holds {len(mixtures)} mixtures {mixtures}: choose one with --mixture_name"
                )
            name = mixtures[0]
        if name not in mixtures:
            raise KeyError(f"no mixture named {name!r}; the file holds {mixtures}")
        spec = spec[name]
    try:
        pairs = [(k, w) for k, w in spec]
    except (TypeError, ValueError):
        raise ValueError(f"a mixture must be a list of [key, weight] pairs, got {describe(spec)}") from None
    return _checked_weights(pairs, f"mixture {name!r}" if name else "the mixture")


def _checked_weights(pairs: list, where: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for k, w in pairs:
        if (
            isinstance(w, bool)
            or not isinstance(w, (int, float, np.number))
            or not (np.isfinite(w) and w >= 0)
        ):
            raise ValueError(f"{where}: the weight of {k!r} must be a finite number >= 0, got {w!r}")
        if str(k) in out:
            raise ValueError(f"{where}: {k!r} appears twice")
        out[str(k)] = float(w)
    if not any(w > 0 for w in out.values()):
        raise ValueError(f"{where}: no weight is > 0 ({out})")
    return out


class MixtureDataset(torch.utils.data.Dataset):
    """Weighted mixture of ``SpatialVLAFrameDataset`` s, each with its own statistics / intrinsics.

    Position ``p`` (any int >= 0) -> (dataset, frame) is a pure function of (seed, p): dataset chosen with
    probability proportional to its weight (times its size when ``balance_by_size``), frame uniform.
    ``len`` is the epoch size (default: total frames); positions of epoch ``e`` are ``e*len ..``.
    """

    def __init__(
        self,
        datasets: Mapping[str, SpatialVLAFrameDataset],
        weights: Mapping[str, float],
        seed: int = 0,
        samples_per_epoch: int | None = None,
        balance_by_size: bool = False,
        block_size: int = 4096,
    ) -> None:
        missing = set(weights) - set(datasets)
        if missing:
            raise KeyError(
                f"weights name datasets that were not given: {sorted(missing)}; given datasets: {sorted(datasets)}"
            )
        for k, w in weights.items():
            if (
                isinstance(w, bool)
                or not isinstance(w, (int, float, np.number))
                or not (np.isfinite(w) and w >= 0)
            ):
                raise ValueError(f"the mixture weight of {k!r} must be a finite number >= 0, got {w!r}")
        self.keys = [k for k in weights if weights[k] > 0]
        if not self.keys:
            raise ValueError(f"no mixture weight is > 0: {dict(weights)}")
        unused = sorted(set(datasets) - set(self.keys))
        if unused:
            warnings.warn(f"datasets {unused} have no (or a zero) mixture weight and are not used", UserWarning,
                          stacklevel=2)  # fmt: skip
        self.datasets = [datasets[k] for k in self.keys]
        w = np.array([weights[k] for k in self.keys], dtype=np.float64)
        if balance_by_size:
            w = w * np.array([len(d) for d in self.datasets], dtype=np.float64)
        self.probs = w / w.sum()
        self.sizes = np.array([len(d) for d in self.datasets], dtype=np.int64)
        self.seed = int(seed)
        self.samples_per_epoch = int(samples_per_epoch or self.sizes.sum())
        self.block_size = int(block_size)
        self._block: tuple[int, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return self.samples_per_epoch

    def _draw_block(self, block: int) -> tuple[np.ndarray, np.ndarray]:
        if self._block is None or self._block[0] != block:
            rng = np.random.default_rng([self.seed, block])
            which = rng.choice(len(self.keys), size=self.block_size, p=self.probs)
            frame = np.floor(rng.random(self.block_size) * self.sizes[which]).astype(np.int64)
            self._block = (block, which, frame)
        return self._block[1], self._block[2]

    def locate(self, position: int) -> tuple[int, int]:
        """(dataset number, frame index) of stream ``position``."""
        which, frame = self._draw_block(position // self.block_size)
        j = position % self.block_size
        return int(which[j]), int(frame[j])

    def locate_many(self, positions: np.ndarray) -> np.ndarray:
        """(n,) positions -> (n,) dataset numbers (vectorised per block)."""
        positions = np.asarray(positions, dtype=np.int64)
        out = np.empty(len(positions), dtype=np.int64)
        for b in np.unique(positions // self.block_size):
            sel = positions // self.block_size == b
            out[sel] = self._draw_block(int(b))[0][positions[sel] % self.block_size]
        return out

    def __getitem__(self, position: int) -> dict[str, Any]:
        if isinstance(position, bool) or not isinstance(position, (int, np.integer)) or position < 0:
            raise IndexError(f"mixture positions are integers >= 0 (a stream position), got {position!r}")
        d, frame = self.locate(int(position))
        sample = self.datasets[d].sample(frame, (self.seed, int(position)))
        sample["position"] = int(position)
        return sample


class MixtureSampler(torch.utils.data.Sampler[int]):
    """Ordered, resumable, DDP-sharded stream of mixture positions.

    Yields ``epoch * len(mixture) + consumed + k * world_size + rank`` for k = 0, 1, ... within the
    epoch. ``consumed`` counts global samples (all ranks) already used; ``state_dict()`` reports the
    positions handed out so far, ``load_state_dict`` (or ``set_epoch``) restarts the stream there.
    """

    def __init__(self, mixture: MixtureDataset, rank: int = 0, world_size: int = 1) -> None:
        self.n = len(mixture)
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0
        self.consumed = 0
        self._handed_out = 0

    def __len__(self) -> int:
        return max(0, (self.n - self.consumed - self.rank + self.world_size - 1) // self.world_size)

    def __iter__(self) -> Iterator[int]:
        base = self.epoch * self.n
        self._handed_out = self.consumed
        for p in range(self.consumed + self.rank, self.n, self.world_size):
            self._handed_out = p - self.rank + self.world_size
            yield base + p

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.consumed = int(epoch), 0

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "consumed": min(self._handed_out, self.n)}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        self.epoch, self.consumed = int(state["epoch"]), int(state["consumed"])
        self._handed_out = self.consumed
