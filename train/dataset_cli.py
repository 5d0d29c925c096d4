"""``spatialvla-dataset``: get data into the LeRobot v3 format the trainer reads, and look at it.

    spatialvla-dataset synthetic OUT [--episodes N]      # smooth synthetic RGB-D episodes (smoke tests)
    spatialvla-dataset convert SRC OUT [--fps F]         # one .npz per episode -> LeRobot v3
    spatialvla-dataset info ROOT [--json]                # features, episodes, fps, stats, depth / K guess

``convert`` source layout (``SRC/*.npz``, one episode per file, episodes in file-name order, loaded with
``allow_pickle=False``):

=============== ================================ =====================================================
key             shape / dtype                    meaning
=============== ================================ =====================================================
``image``       (T, H, W, 3) uint8               RGB frames (required)
``action``      (T, 7) float                     xyz, roll/pitch/yaw deltas, gripper (required)
``instruction`` () str                           the episode's language instruction (required)
``depth_m``     (T, H, W) float, metres          metric depth, 0 or NaN = invalid (optional) ...
``depth_mm``    (T, H, W) uint16, millimetres    ... or the same already in millimetres (not both)
``intrinsic``   (3, 3) or (T, 3, 3) float        pinhole K in the pixels of ``image`` (optional)
``state``       (T, S) float                     proprioception (optional)
=============== ================================ =====================================================

``SRC/meta.json`` may give ``{"fps": 10, "robot_type": "..."}`` (``--fps`` / ``--robot-type`` win).

All or nothing: every episode is checked before anything is written (keys, shapes, dtypes, finite
actions / state, depth in its declared unit: a median valid depth outside 0.01-20 m is refused naming the
likely unit mistake, ``--allow-implausible-depth`` accepts it; K against the image size: a principal point
more than 20% of the width / height off the image centre is K for another resolution,
``--allow-off-centre-principal-point`` accepts it). The dataset is written to a hidden folder beside OUT and
renamed to OUT once complete: after an error nothing is left behind and an existing OUT is untouched.

Written features: ``observation.images.image`` (video), ``action``, and where present
``observation.depth`` (LeRobot depth video; ``--depth-storage uint16``: uint16 mm, 0 = invalid),
``observation.intrinsic`` (float32 (3, 3) per frame),
``observation.state``. Train on it with ``--depth_key observation.depth --intrinsic_feature
observation.intrinsic`` (``info`` prints the flags for any dataset). Format facts: docs/LEROBOT_FORMAT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..conventions import ACTION_DIM_NAMES
from ..lerobot_io import LeRobotWriter, depth_to_mm, write_synthetic_dataset

__all__ = ["convert_npz_folder", "dataset_info", "load_npz_episode", "main", "validate_npz_folder"]

REQUIRED_KEYS = ("image", "action", "instruction")
OPTIONAL_KEYS = ("depth_m", "depth_mm", "intrinsic", "state")
IMAGE_KEY, DEPTH_KEY, K_KEY, STATE_KEY = (
    "observation.images.image",
    "observation.depth",
    "observation.intrinsic",
    "observation.state",
)


# ------------------------------------------------------------------------------------------ convert
#: opt-out flags of the convert checks (named in their messages)
ALLOW_DEPTH_FLAG = "--allow-implausible-depth"
ALLOW_K_FLAG = "--allow-off-centre-principal-point"


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    """The named arrays of one ``.npz`` (``allow_pickle=False``); ValueError naming the file (and key) when it
    is not a readable archive of plain arrays."""
    import zipfile

    unreadable = (OSError, EOFError, zipfile.BadZipFile)
    try:
        npz = np.load(path, allow_pickle=False)
    except (*unreadable, ValueError) as err:
        why = (
            "not a zip archive of .npy arrays; pickled data is never loaded" if "pickle" in str(err) else err
        )
        raise ValueError(
            f"{path.name}: not a readable .npz archive ({why}); write each episode with "
            "np.savez(path, image=..., action=..., instruction=...)"
        ) from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ValueError(
            f"{path.name}: holds a single array of shape {np.shape(npz)}, not an .npz archive of named arrays "
            "(image, action, instruction, ...); write it with np.savez(path, image=..., action=..., ...)"
        )
    data = {}
    with npz:
        for key in npz.files:
            try:
                data[key] = npz[key]
            except ValueError:  # an object array: it would need pickle
                raise ValueError(
                    f"{path.name}: {key} is an object (pickled) array, which is never loaded; store plain "
                    "numeric arrays and a str instruction (np.array('...'))"
                ) from None
            except unreadable as err:
                raise ValueError(f"{path.name}: {key} cannot be read ({err}): truncated file?") from None
    return data


def _numeric(name: str, key: str, values: np.ndarray, kinds: str = "fiu") -> None:
    if values.dtype.kind not in kinds:
        raise ValueError(f"{name}: {key} must be numeric, got dtype {values.dtype}")


def load_npz_episode(
    path: str | Path, allow_implausible_depth: bool = False, allow_off_centre_principal_point: bool = False
) -> dict[str, Any]:
    """One source episode -> {"image", "action", "instruction", optional "depth_mm", "intrinsic",
    "state"} validated: keys, shapes, dtypes, finiteness, depth units (a plausible valid median,
    ``inputs_spatialvla.check_depth_plausible``) and K against the image size
    (``validation.check_principal_point_centred``). Raises ValueError naming file and key; the two flags
    skip the depth-plausibility and principal-point rules."""
    from ..validation import check_finite  # imports torch: not at module level (--help stays fast)

    path = Path(path)
    data = _load_npz(path)
    unknown = sorted(set(data) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise ValueError(f"{path.name}: unknown keys {unknown}; accepted: {[*REQUIRED_KEYS, *OPTIONAL_KEYS]}")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path.name}: missing required keys {missing} (have {sorted(data)})")
    image, action = data["image"], data["action"]
    if image.ndim != 4 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{path.name}: image must be (T, H, W, 3) uint8, got {image.shape} {image.dtype}")
    length, height, width = image.shape[:3]
    if length == 0:
        raise ValueError(f"{path.name}: empty episode (0 frames)")
    if height < 2 or width < 2:
        raise ValueError(
            f"{path.name}: image frames are {height} x {width} (H x W); videos need at least 2 x 2"
        )
    if action.shape != (length, 7) or not np.issubdtype(action.dtype, np.floating):
        raise ValueError(
            f"{path.name}: action must be ({length}, 7) float, got {action.shape} {action.dtype}"
        )
    check_finite(f"{path.name}: action", action, axis_names=("frame", "dim"), dim_names=ACTION_DIM_NAMES)
    instruction = data["instruction"]
    if instruction.ndim != 0 or instruction.dtype.kind != "U" or not str(instruction).strip():
        raise ValueError(f"{path.name}: instruction must be a non-empty string, got {instruction!r}")
    out: dict[str, Any] = {
        "image": image,
        "action": action.astype(np.float32),
        "instruction": str(instruction),
    }
    if "depth_m" in data and "depth_mm" in data:
        raise ValueError(f"{path.name}: give depth_m (metres) or depth_mm (uint16 millimetres), not both")
    if "depth_m" in data or "depth_mm" in data:
        out["depth_mm"] = _depth_mm(data, path.name, (length, height, width), allow_implausible_depth)
    if "intrinsic" in data:
        out["intrinsic"] = _intrinsics(
            data["intrinsic"], path.name, length, (height, width), allow_off_centre_principal_point
        )
    if "state" in data:
        state = data["state"]
        _numeric(path.name, "state", state, "fiub")
        if state.ndim != 2 or state.shape[0] != length or state.shape[1] == 0:
            raise ValueError(f"{path.name}: state must be ({length}, S) with S >= 1, got {state.shape}")
        check_finite(f"{path.name}: state", state, axis_names=("frame", "dim"))
        out["state"] = state.astype(np.float32)
    return out


def _depth_mm(
    data: dict[str, np.ndarray], name: str, shape: tuple[int, int, int], allow_implausible: bool = False
) -> np.ndarray:
    """``depth_m`` (float metres) or ``depth_mm`` (uint16 millimetres) -> uint16 millimetres, refused when
    its shape, dtype or values are wrong or its valid median is implausible for the declared unit."""
    from ..inputs_spatialvla import check_depth_plausible  # imports torch: not at module level

    key = "depth_m" if "depth_m" in data else "depth_mm"
    depth = data[key]
    if depth.shape != shape:
        raise ValueError(f"{name}: {key} must be {shape} like the image, got {depth.shape}")
    if key == "depth_mm":
        if depth.dtype != np.uint16:
            raise ValueError(
                f"{name}: depth_mm must be uint16 millimetres, got {depth.dtype}; use depth_m for metres"
            )
        check_depth_plausible(
            depth, declared_unit="mm", name=f"{name}: depth_mm", allow_implausible=allow_implausible,
            opt_out=ALLOW_DEPTH_FLAG,
        )  # fmt: skip
        return depth
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"{name}: depth_m must be float metres, got {depth.dtype}; use depth_mm for uint16 mm"
        )
    if np.isinf(depth).any() or (depth < 0).any():
        raise ValueError(f"{name}: depth_m has negative or infinite values (0 or NaN mark invalid pixels)")
    check_depth_plausible(
        depth, declared_unit="m", name=f"{name}: depth_m", allow_implausible=allow_implausible,
        opt_out=ALLOW_DEPTH_FLAG,
    )  # fmt: skip
    try:
        return depth_to_mm(depth)
    except ValueError as err:
        raise ValueError(f"{name}: depth_m: {err}") from None


def _intrinsics(
    K: np.ndarray, name: str, length: int, image_hw: tuple[int, int], allow_off_centre: bool = False
) -> np.ndarray:
    """(3, 3) or (T, 3, 3) pinhole K in the pixels of the ``image_hw`` frames -> (T, 3, 3) float32."""
    from ..ego3d import validate_intrinsics  # imports torch: not at module level
    from ..validation import check_principal_point_centred

    _numeric(name, "intrinsic", K)
    if K.shape not in ((3, 3), (length, 3, 3)):
        raise ValueError(f"{name}: intrinsic must be (3, 3) or ({length}, 3, 3), got {K.shape}")
    validate_intrinsics(K, name=f"{name}: intrinsic")
    if not allow_off_centre:
        h, w = image_hw
        check_principal_point_centred(K, h, w, name=f"{name}: intrinsic", opt_out=ALLOW_K_FLAG)
    return np.ascontiguousarray(np.broadcast_to(K, (length, 3, 3)), dtype=np.float32)


def _features(first: dict[str, Any]) -> dict[str, dict]:
    h, w = first["image"].shape[1:3]
    features: dict[str, dict] = {
        IMAGE_KEY: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]},
        "action": {
            "dtype": "float32",
            "shape": [7],
            "names": list(ACTION_DIM_NAMES),
        },
    }
    if "depth_mm" in first:
        features[DEPTH_KEY] = {"dtype": "uint16", "shape": [h, w], "names": ["height", "width"]}
    if "intrinsic" in first:
        features[K_KEY] = {"dtype": "float32", "shape": [3, 3], "names": None}
    if "state" in first:
        features[STATE_KEY] = {"dtype": "float32", "shape": [first["state"].shape[1]], "names": None}
    return features


def _frames(episode: dict[str, Any]) -> dict[str, np.ndarray]:
    frames = {IMAGE_KEY: episode["image"], "action": episode["action"]}
    for key, name in (("depth_mm", DEPTH_KEY), ("intrinsic", K_KEY), ("state", STATE_KEY)):
        if key in episode:
            frames[name] = episode[key]
    return frames


def _same_layout(first: dict[str, Any], ep: dict[str, Any], name: str) -> None:
    keys_a, keys_b = (
        sorted(k for k in first if k != "instruction"),
        sorted(k for k in ep if k != "instruction"),
    )
    if keys_a != keys_b:
        raise ValueError(
            f"{name}: keys {keys_b} differ from the first episode's {keys_a}; every episode needs the same"
        )
    for k in keys_a:
        if first[k].shape[1:] != ep[k].shape[1:]:
            raise ValueError(
                f"{name}: {k} frame shape {ep[k].shape[1:]} differs from the first episode's {first[k].shape[1:]}"
            )


def _source_meta(src: Path) -> dict[str, Any]:
    """``SRC/meta.json`` ({} when absent); ValueError naming the file when it is not a JSON object."""
    path = src / "meta.json"
    if not path.exists():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"convert: {path} is not valid JSON ({err})") from None
    if not isinstance(meta, dict):
        raise ValueError(
            f'convert: {path} must be a JSON object like {{"fps": 10}}, got {type(meta).__name__}'
        )
    return meta


def _frame_rate(fps: Any, meta: dict[str, Any]) -> int:
    """The positive integer frame rate from ``--fps`` or ``meta.json`` (ValueError otherwise)."""
    value = fps if fps is not None else meta.get("fps")
    if value is None:
        raise ValueError('convert: the frame rate is unknown; pass --fps or put {"fps": N} in SRC/meta.json')
    integral = isinstance(value, (int, np.integer)) or (isinstance(value, float) and value.is_integer())
    if isinstance(value, bool) or not integral or value <= 0:
        raise ValueError(
            f"convert: the frame rate must be a positive integer (frames per second), got {value!r}"
        )
    return int(value)


def _check_out(out: Path, overwrite: bool) -> None:
    """OUT may be absent, an empty folder, or (with ``overwrite``) a dataset; anything else is refused, so
    convert never deletes a folder that is not a dataset."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"convert: {out} exists and is a file, not a dataset folder")
    if (out / "meta" / "info.json").exists():
        if not overwrite:
            raise FileExistsError(f"{out} already holds a dataset; pass --overwrite to replace it")
        return
    held = sorted(p.name for p in out.iterdir())
    if held:
        raise FileExistsError(
            f"convert: {out} exists and is not a LeRobot dataset (it holds {held[:10]}); convert replaces only "
            "a dataset (with --overwrite): choose another OUT"
        )


def _check_video_size(height: int, width: int) -> None:
    """The video encoder in use takes frames of this size (H.264 needs even sides)."""
    from ..lerobot_io import pick_video_codec

    _, codec = pick_video_codec()
    if codec == "h264" and (height % 2 or width % 2):
        raise ValueError(
            f"convert: the image frames are {height} x {width} (H x W), but the H.264 encoder (the only one "
            "this FFmpeg has) needs even sides: crop or pad the images by one pixel"
        )


def _check_depth_storable(depth_mm: np.ndarray, name: str, depth_storage: str) -> None:
    """Depth the writer cannot store as ``depth_storage`` is refused before anything is written: a LeRobot
    depth video (the default quantiser, ``lerobot_io.depth.DepthQuantizer``) holds about 10 mm to 10 m."""
    if depth_storage != "video":
        return
    from ..lerobot_io.depth import DepthQuantizer

    try:
        DepthQuantizer().quantize_mm(depth_mm)
    except ValueError as err:
        raise ValueError(f"{name}: depth: {err} (convert: --depth-storage uint16)") from None


def validate_npz_folder(
    files: Sequence[Path],
    allow_implausible_depth: bool = False,
    allow_off_centre_principal_point: bool = False,
    progress: bool = False,
    depth_storage: str = "video",
) -> dict[str, Any]:
    """Check every episode (``load_npz_episode``; depth also against ``depth_storage``) and that all share
    the first one's layout, before anything is written. Returns the first episode. Raises ValueError naming
    the file; a dataset whose depth has no valid pixel at all (e.g. metres below 1 cast to uint16) is
    refused too."""
    from tqdm.auto import tqdm

    first: dict[str, Any] | None = None
    any_depth = False
    for path in tqdm(files, desc="check", unit="ep", disable=not progress):
        episode = load_npz_episode(path, allow_implausible_depth, allow_off_centre_principal_point)
        if first is None:
            first = episode
        _same_layout(first, episode, path.name)
        if "depth_mm" in episode:
            _check_depth_storable(episode["depth_mm"], path.name, depth_storage)
            any_depth = any_depth or bool(episode["depth_mm"].any())  # uint16 millimetres: 0 = invalid
    assert first is not None
    if "depth_mm" in first and not any_depth and not allow_implausible_depth:
        raise ValueError(
            f"convert: the depth of all {len(files)} episode(s) has no valid pixel (every value 0 / NaN): "
            "metres cast to uint16 become 0 below 1 m (store np.round(depth_m * 1000).astype(np.uint16) as "
            f"depth_mm, or float metres as depth_m); leave depth out if there is none, or pass {ALLOW_DEPTH_FLAG}"
        )
    _check_video_size(*first["image"].shape[1:3])
    return first


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished dataset ``tmp`` to ``out``; an existing ``out`` (a dataset, or an empty folder) is
    moved aside first and deleted only once ``tmp`` is in place (restored if the rename fails)."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".replaced", dir=out.parent))
    os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def convert_npz_folder(
    src: str | Path,
    out: str | Path,
    fps: int | None = None,
    robot_type: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    allow_implausible_depth: bool = False,
    allow_off_centre_principal_point: bool = False,
    depth_storage: str = "video",
) -> Path:
    """Convert ``src/*.npz`` (layout in the module docstring) to a LeRobot v3 dataset at ``out``, all or
    nothing.

    Every episode is validated first (:func:`validate_npz_folder`); the dataset is then written to a hidden
    temporary folder beside ``out`` and renamed to ``out`` only when complete. On any error nothing is left
    behind and an existing ``out`` is untouched; with ``overwrite`` an existing dataset at ``out`` is
    replaced only by a complete new one. ``out`` may not be a non-empty folder that is not a dataset.
    ``allow_implausible_depth`` / ``allow_off_centre_principal_point`` skip those two checks (``--allow-...``).
    ``depth_storage``: "video" (LeRobot's native depth video, default) or "uint16" (``LeRobotWriter``).
    """
    from tqdm.auto import tqdm

    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise FileNotFoundError(f"convert: source folder {src} does not exist")
    files = sorted(src.glob("*.npz"))
    if not files:
        raise FileNotFoundError(
            f"convert: no *.npz episodes in {src} (layout: spatialvla-dataset convert --help)"
        )
    meta = _source_meta(src)
    fps = _frame_rate(fps, meta)
    robot_type = robot_type or meta.get("robot_type", "unknown")
    if not isinstance(robot_type, str):
        raise ValueError(f"convert: robot_type must be a string, got {robot_type!r}")
    target = Path(os.path.abspath(out))  # "." has no name, and no parent to write beside
    _check_out(target, overwrite)
    from ..lerobot_io.writer import DEPTH_STORAGE

    if depth_storage not in DEPTH_STORAGE:
        raise ValueError(
            f"convert: depth_storage must be one of {list(DEPTH_STORAGE)}, got {depth_storage!r}"
        )
    first = validate_npz_folder(
        files, allow_implausible_depth, allow_off_centre_principal_point, progress, depth_storage
    )
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    writer = None
    try:
        writer = LeRobotWriter(tmp, fps, _features(first), robot_type=robot_type, depth_storage=depth_storage)
        for path in tqdm(files, desc="convert", unit="ep", disable=not progress):
            episode = first if path == files[0] else load_npz_episode(path, True, True)  # checked above
            writer.add_episode(_frames(episode), episode["instruction"])
        writer.finalize()
        _move_into_place(tmp, target)
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# ------------------------------------------------------------------------------------------ info
def _looks_like_depth(name: str, ft: dict, image_hw: list[tuple[int, int]]) -> bool:
    """A LeRobot depth video (``is_depth_map``) or a 2-D numeric depth column (uint16 mm / float m); a
    colour video or image is never depth, whatever its name."""
    from ..lerobot_io.depth import is_depth_video

    shape = tuple(ft.get("shape", ()))
    two_d = len(shape) == 2 and ft.get("dtype") in ("uint16", "float32", "float16", "float64")
    return (
        is_depth_video(ft)
        or ("depth" in name.lower() and two_d)
        or (two_d and shape in image_hw and ft.get("dtype") == "uint16")
    )


def _depth_summary(root: Path, keys: Sequence[str]) -> dict[str, dict[str, Any]]:
    """{depth key: {"min_m", "median_m", "max_m" (valid pixels, metres; None without any),
    "valid_fraction", "unit" (as stored), "frames" (sampled), "problem" (None, or why the depth is
    implausible / unreadable)}} over up to 64 frames spread over the dataset (``LeRobotDataset.depth_sample``;
    ``inputs_spatialvla.depth_median`` and ``check_depth_plausible``, the checks convert and training apply)."""
    if not keys:
        return {}
    from ..inputs_spatialvla import check_depth_plausible, depth_median
    from ..lerobot_io import LeRobotDataset

    unreadable = (ValueError, KeyError, OSError, RuntimeError)
    try:
        ds = LeRobotDataset(root, cache_episodes=0)
    except unreadable as err:
        return {k: {"problem": f"not read: {err}"} for k in keys}
    out: dict[str, dict[str, Any]] = {}
    for key in keys:
        try:
            values, unit = ds.depth_sample(key)
        except unreadable as err:
            out[key] = {"problem": f"not read: {err}"}
            continue
        summary: dict[str, Any] = {
            k: (None if isinstance(v, float) and v != v else v) for k, v in depth_median(values, unit).items()
        }  # NaN (no valid pixel) -> None: valid JSON
        summary.update(unit=unit, frames=len(values), problem=None)
        try:
            check_depth_plausible(
                values, declared_unit=unit, name=key, opt_out="--allow_implausible_depth True"
            )
        except ValueError as err:
            summary["problem"] = str(err)
        out[key] = summary
    return out


def _depth_summary_lines(summary: dict[str, Any]) -> list[str]:
    """``format_info`` lines of one ``_depth_summary`` entry."""
    if summary.get("median_m") is not None:
        lines = [
            f"      depth: valid {summary['min_m']:.3g} to {summary['max_m']:.3g} m, median "
            f"{summary['median_m']:.3g} m ({summary['valid_fraction']:.0%} of the sampled pixels valid, "
            f"{summary['frames']} frames, stored in {summary['unit']})"
        ]
    elif "frames" in summary:
        lines = [f"      depth: no valid pixel in the {summary['frames']} sampled frames"]
    else:
        lines = []
    if summary.get("problem"):
        lines.append(f"      PROBLEM: {summary['problem']}")
    return lines


def dataset_info(root: str | Path) -> dict[str, Any]:
    """Machine summary of a LeRobot v3 dataset: counts, fps, features, stats, the depth / K features and
    the training flags they imply. Raises FileNotFoundError when ``root`` is not a dataset."""
    from ..lerobot_io.depth import DepthQuantizer, is_depth_video
    from ..lerobot_io.layout import is_flat_intrinsic, read_tasks

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{root} is not a LeRobot v3 dataset: {info_path} is missing")
    info = json.loads(info_path.read_text())
    features = info.get("features", {})
    images = [k for k, f in features.items() if f.get("dtype") in ("video", "image")]
    image_hw = [tuple(features[k]["shape"][:2]) for k in images]
    depth = [k for k, f in features.items() if _looks_like_depth(k, f, image_hw)]
    intrinsics = [
        k
        for k, f in features.items()
        if (tuple(f.get("shape", ())) == (3, 3) and "float" in str(f.get("dtype"))) or is_flat_intrinsic(f)
    ]
    rgb = [k for k in images if k not in depth]
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    tasks_path = root / "meta" / "tasks.parquet"
    tasks = read_tasks(tasks_path) if tasks_path.exists() else []  # LeRobot's layout or the older one
    depth_videos = {}
    for k in depth:
        if is_depth_video(features[k]):
            q = DepthQuantizer.from_info(features[k].get("info"))
            depth_videos[k] = {
                "depth_min_m": q.depth_min_m, "depth_max_m": q.depth_max_m, "shift_m": q.shift_m,
                "use_log": q.use_log, "unit": (features[k].get("info") or {}).get("depth_unit"),
                "max_error_mm_at_1m": round(q.max_error_mm(1.0), 3), "max_error_mm_at_5m": round(q.max_error_mm(5.0), 3),
            }  # fmt: skip
    flags = []
    if rgb:
        flags += ["--image_key", rgb[0]]
    if depth:
        flags += ["--depth_key", depth[0]]
    if intrinsics:
        flags += ["--intrinsic_feature", intrinsics[0]]
    return {
        "root": str(root),
        "codebase_version": info.get("codebase_version"),
        "robot_type": info.get("robot_type"),
        "episodes": info.get("total_episodes"),
        "frames": info.get("total_frames"),
        "fps": info.get("fps"),
        "tasks": tasks,
        "features": {k: {"dtype": f.get("dtype"), "shape": f.get("shape")} for k, f in features.items()},
        "image_features": rgb,
        "depth_features": depth,
        "depth_summary": _depth_summary(root, depth),
        "depth_videos": depth_videos,
        "intrinsic_features": intrinsics,
        "stats_features": sorted(stats),
        "action_dim": (features.get("action", {}).get("shape") or [None])[0],
        "train_flags": flags,
    }


def format_info(summary: dict[str, Any]) -> str:
    """Human-readable ``dataset_info`` summary."""
    lines = [
        f"{summary['root']}: LeRobot {summary['codebase_version']}, robot {summary['robot_type']}",
        f"  {summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps, "
        f"{len(summary['tasks'])} tasks",
    ]
    lines += [f"    task: {t}" for t in summary["tasks"][:10]]
    if len(summary["tasks"]) > 10:
        lines.append(f"    ... {len(summary['tasks']) - 10} more")
    lines.append("  features:")
    for name, ft in summary["features"].items():
        role = (
            " <- image" if name in summary["image_features"]
            else " <- depth" if name in summary["depth_features"]
            else " <- intrinsics (K)" if name in summary["intrinsic_features"]
            else ""
        )  # fmt: skip
        stats = "" if name in summary["stats_features"] else " (no stats)"
        lines.append(f"    {name}: {ft['dtype']} {ft['shape']}{stats}{role}")
        lines += _depth_summary_lines(summary.get("depth_summary", {}).get(name, {}))
        q = summary.get("depth_videos", {}).get(name)
        if q:
            lines.append(
                f"      LeRobot depth video: 12-bit {'log' if q['use_log'] else 'linear'} codes over "
                f"{q['depth_min_m']}..{q['depth_max_m']} m (shift {q['shift_m']} m, recorded in {q['unit']}); "
                f"read as metres, code 0 = invalid; max error {q['max_error_mm_at_1m']} mm at 1 m, "
                f"{q['max_error_mm_at_5m']} mm at 5 m"
            )
    if not summary["depth_features"]:
        lines.append("  no depth feature: pre-training then needs the model's ZoeDepth (use_vision_zoe)")
    if not summary["intrinsic_features"]:
        lines.append("  no per-frame intrinsics: give the camera explicitly when training")
    lines.append("  train with: " + " ".join(summary["train_flags"]))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    from ..cli_errors import DefaultsHelpFormatter  # each default shown once

    p = argparse.ArgumentParser(
        prog="spatialvla-dataset",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 2)[2] if __doc__ else None,
        formatter_class=DefaultsHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "synthetic",
        help="write a small synthetic RGB-D dataset (smoke tests)",
        formatter_class=DefaultsHelpFormatter,
    )
    s.add_argument("out", help="output dataset folder")
    s.add_argument("--episodes", type=int, default=3, help="number of episodes")
    s.add_argument("--length", type=int, default=16, help="frames per episode")
    s.add_argument("--image-size", type=int, default=64, help="image side in pixels")
    s.add_argument("--fps", type=int, default=10, help="frames per second")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--no-depth", action="store_true", help="leave the depth feature out")
    s.add_argument(
        "--depth-storage", choices=("video", "uint16"), default="video",
        help="depth as LeRobot's native 12-bit depth video (default; LeRobot's loader and tools read it) or as "
        "a lossless uint16 millimetre (H, W) column (older layout; LeRobot's tools cannot process it)",
    )  # fmt: skip
    s.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    c = sub.add_parser(
        "convert",
        help="convert SRC/*.npz episodes (one per file) to LeRobot v3",
        description="Convert SRC/*.npz episodes (one per file) to a LeRobot v3 dataset at OUT.",
        epilog=p.epilog,  # the source layout table
        formatter_class=DefaultsHelpFormatter,
    )
    c.add_argument("src", help="folder of .npz episodes (layout: the table below)")
    c.add_argument("out", help="output dataset folder")
    c.add_argument("--fps", type=int, default=None, help="frame rate (else SRC/meta.json's fps)")
    c.add_argument("--robot-type", default=None, help="recorded in info.json")
    c.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    c.add_argument(
        "--depth-storage", choices=("video", "uint16"), default="video",
        help="depth as LeRobot's native 12-bit depth video (about 10 mm to 10 m) or as a lossless uint16 "
        "millimetre (H, W) column",
    )  # fmt: skip
    c.add_argument(
        ALLOW_DEPTH_FLAG, action="store_true",
        help="accept depth whose median valid depth is outside 0.01-20 m (refused by default as a unit mistake)",
    )  # fmt: skip
    c.add_argument(
        ALLOW_K_FLAG, action="store_true",
        help="accept intrinsics whose principal point is more than 20%% of the image size off its centre "
        "(refused by default: K for another resolution)",
    )  # fmt: skip
    i = sub.add_parser("info", help="summarise a LeRobot v3 dataset", formatter_class=DefaultsHelpFormatter)
    i.add_argument("root", help="dataset folder")
    i.add_argument("--json", action="store_true", help="print the machine summary as JSON")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "synthetic":
        out = Path(args.out)
        if args.episodes < 1 or args.length < 1:
            raise SystemExit("spatialvla-dataset synthetic: --episodes and --length must be >= 1")
        if (out / "meta" / "info.json").exists() and not args.overwrite:
            raise SystemExit(f"{out} already holds a dataset; pass --overwrite to replace it")
        if out.exists():
            shutil.rmtree(out)
        root = write_synthetic_dataset(
            out, lengths=[args.length] * args.episodes, height=args.image_size, width=args.image_size,
            fps=args.fps, seed=args.seed, depth=not args.no_depth, depth_storage=args.depth_storage,
        )  # fmt: skip
        print(format_info(dataset_info(root)))
    elif args.command == "convert":
        root = convert_npz_folder(
            args.src, args.out, args.fps, args.robot_type, args.overwrite,
            allow_implausible_depth=args.allow_implausible_depth,
            allow_off_centre_principal_point=args.allow_off_centre_principal_point,
            depth_storage=args.depth_storage,
        )  # fmt: skip
        print(format_info(dataset_info(root)))
    else:
        summary = dataset_info(args.root)
        print(json.dumps(summary, indent=2) if args.json else format_info(summary))
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "spatialvla-dataset"))
