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
Written features: ``observation.images.image`` (video), ``action``, and where present
``observation.depth`` (uint16 mm, 0 = invalid), ``observation.intrinsic`` (float32 (3, 3) per frame),
``observation.state``. Train on it with ``--depth_key observation.depth --intrinsic_feature
observation.intrinsic`` (``info`` prints the flags for any dataset). Format facts: docs/LEROBOT_FORMAT.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..conventions import ACTION_DIM_NAMES
from ..ego3d import validate_intrinsics
from ..lerobot_io import LeRobotWriter, depth_to_mm, write_synthetic_dataset
from ..validation import check_finite

__all__ = ["convert_npz_folder", "dataset_info", "load_npz_episode", "main"]

REQUIRED_KEYS = ("image", "action", "instruction")
OPTIONAL_KEYS = ("depth_m", "depth_mm", "intrinsic", "state")
IMAGE_KEY, DEPTH_KEY, K_KEY, STATE_KEY = (
    "observation.images.image",
    "observation.depth",
    "observation.intrinsic",
    "observation.state",
)


# ------------------------------------------------------------------------------------------ convert
def load_npz_episode(path: str | Path) -> dict[str, Any]:
    """One source episode -> {"image", "action", "instruction", optional "depth_mm", "intrinsic",
    "state"} validated (shapes agree, finite, units explicit). Raises ValueError naming file and key."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as npz:
        data = {k: npz[k] for k in npz.files}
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
        out["depth_mm"] = _depth_mm(data, path.name, (length, height, width))
    if "intrinsic" in data:
        out["intrinsic"] = _intrinsics(data["intrinsic"], path.name, length)
    if "state" in data:
        state = data["state"]
        if state.ndim != 2 or state.shape[0] != length:
            raise ValueError(f"{path.name}: state must be ({length}, S), got {state.shape}")
        check_finite(f"{path.name}: state", state, axis_names=("frame", "dim"))
        out["state"] = state.astype(np.float32)
    return out


def _depth_mm(data: dict[str, np.ndarray], name: str, shape: tuple[int, int, int]) -> np.ndarray:
    key = "depth_m" if "depth_m" in data else "depth_mm"
    depth = data[key]
    if depth.shape != shape:
        raise ValueError(f"{name}: {key} must be {shape} like the image, got {depth.shape}")
    if key == "depth_mm":
        if depth.dtype != np.uint16:
            raise ValueError(
                f"{name}: depth_mm must be uint16 millimetres, got {depth.dtype}; use depth_m for metres"
            )
        return depth
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"{name}: depth_m must be float metres, got {depth.dtype}; use depth_mm for uint16 mm"
        )
    if np.isinf(depth).any() or (depth < 0).any():
        raise ValueError(f"{name}: depth_m has negative or infinite values (0 or NaN mark invalid pixels)")
    try:
        return depth_to_mm(depth)
    except ValueError as err:
        raise ValueError(f"{name}: depth_m: {err}") from None


def _intrinsics(K: np.ndarray, name: str, length: int) -> np.ndarray:
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (length, 3, 3))
    if K.shape != (length, 3, 3):
        raise ValueError(f"{name}: intrinsic must be (3, 3) or ({length}, 3, 3), got {K.shape}")
    validate_intrinsics(K, name=f"{name}: intrinsic")
    return np.ascontiguousarray(K, dtype=np.float32)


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


def convert_npz_folder(
    src: str | Path,
    out: str | Path,
    fps: int | None = None,
    robot_type: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Convert ``src/*.npz`` (layout in the module docstring) to a LeRobot v3 dataset at ``out``."""
    from tqdm.auto import tqdm

    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise FileNotFoundError(f"convert: source folder {src} does not exist")
    files = sorted(src.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"convert: no *.npz episodes in {src} (layout: spatialvla-dataset --help)")
    meta = json.loads((src / "meta.json").read_text()) if (src / "meta.json").exists() else {}
    fps = int(fps or meta.get("fps") or 0)
    if fps <= 0:
        raise ValueError('convert: the frame rate is unknown; pass --fps or put {"fps": N} in SRC/meta.json')
    if (out / "meta" / "info.json").exists() and not overwrite:
        raise FileExistsError(f"{out} already holds a dataset; pass --overwrite to replace it")
    if out.exists():
        shutil.rmtree(out)
    first = load_npz_episode(files[0])
    writer = LeRobotWriter(
        out, fps, _features(first), robot_type=robot_type or meta.get("robot_type", "unknown")
    )
    for path in tqdm(files, desc="convert", unit="ep", disable=not progress):
        episode = first if path == files[0] else load_npz_episode(path)
        _same_layout(first, episode, path.name)
        writer.add_episode(_frames(episode), episode["instruction"])
    return writer.finalize()


# ------------------------------------------------------------------------------------------ info
def _looks_like_depth(name: str, ft: dict, image_hw: list[tuple[int, int]]) -> bool:
    shape = tuple(ft.get("shape", ()))
    two_d = len(shape) == 2 and ft.get("dtype") in ("uint16", "float32", "float16", "float64")
    return (
        "depth" in name.lower()
        and (two_d or ft.get("dtype") in ("video", "image"))
        or (two_d and shape in image_hw and ft.get("dtype") == "uint16")
    )


def dataset_info(root: str | Path) -> dict[str, Any]:
    """Machine summary of a LeRobot v3 dataset: counts, fps, features, stats, the depth / K features and
    the training flags they imply. Raises FileNotFoundError when ``root`` is not a dataset."""
    import pyarrow.parquet as pq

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
        if tuple(f.get("shape", ())) == (3, 3) and "float" in str(f.get("dtype"))
    ]
    rgb = [k for k in images if k not in depth]
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    tasks_path = root / "meta" / "tasks.parquet"
    tasks = pq.read_table(tasks_path).column("__index_level_0__").to_pylist() if tasks_path.exists() else []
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
    if not summary["depth_features"]:
        lines.append("  no depth feature: pre-training then needs the model's ZoeDepth (use_vision_zoe)")
    if not summary["intrinsic_features"]:
        lines.append("  no per-frame intrinsics: give the camera explicitly when training")
    lines.append("  train with: " + " ".join(summary["train_flags"]))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="spatialvla-dataset",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 2)[2] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("synthetic", help="write a small synthetic RGB-D dataset (smoke tests)")
    s.add_argument("out", help="output dataset folder")
    s.add_argument("--episodes", type=int, default=3, help="number of episodes")
    s.add_argument("--length", type=int, default=16, help="frames per episode")
    s.add_argument("--image-size", type=int, default=64, help="image side in pixels")
    s.add_argument("--fps", type=int, default=10, help="frames per second")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--no-depth", action="store_true", help="leave the depth feature out")
    s.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    c = sub.add_parser("convert", help="convert SRC/*.npz episodes (one per file) to LeRobot v3")
    c.add_argument("src", help="folder of .npz episodes (layout: see this command's --help epilog)")
    c.add_argument("out", help="output dataset folder")
    c.add_argument("--fps", type=int, default=None, help="frame rate (else SRC/meta.json's fps)")
    c.add_argument("--robot-type", default=None, help="recorded in info.json")
    c.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    i = sub.add_parser("info", help="summarise a LeRobot v3 dataset")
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
            fps=args.fps, seed=args.seed, depth=not args.no_depth,
        )  # fmt: skip
        print(format_info(dataset_info(root)))
    elif args.command == "convert":
        root = convert_npz_folder(args.src, args.out, args.fps, args.robot_type, args.overwrite)
        print(format_info(dataset_info(root)))
    else:
        summary = dataset_info(args.root)
        print(json.dumps(summary, indent=2) if args.json else format_info(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
