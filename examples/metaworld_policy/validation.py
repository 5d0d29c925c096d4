"""Boundary checks shared by the processor, model, policy, data and training code (see docs/INPUTS.md).

Every check runs once, where a user's value enters, is vectorised, and raises with a message that names
the argument, what was received and what is accepted. Loading helpers fail fast on local paths that do not
exist (no Hub retries), name corrupt ``safetensors`` files from their header alone, and refuse pickle
weight files. The model's input checks (:func:`check_image_inputs`, :func:`check_text_only_ids`,
:func:`check_predict_arguments`) read a tensor's values with a few reductions and one host copy, and
take the slow path that names the problem only when a check fails.

A ``trust_remote_code`` Hub file: it imports the standard library, numpy, torch and ``conventions``.
"""

from __future__ import annotations

import json
import os
import re
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .conventions import ACTION_DIM_NAMES, MAX_DEPTH_M
from .ego3d import intrinsics_valid, validate_intrinsics

__all__ = [
    "ACTION_DIM_NAMES",
    "PRINCIPAL_POINT_MAX_OFFSET",
    "check_finite",
    "check_principal_point_centred",
    "check_image_inputs",
    "check_state_statistics",
    "describe_rigid_problem",
    "rigid_problems",
    "rigid_transforms_valid",
    "check_predict_arguments",
    "check_safetensors_file",
    "check_statistics",
    "check_text_only_ids",
    "check_weights_folder",
    "describe",
    "folder_listing",
    "left_padded_prompt_mask",
    "local_folder",
    "positive_int",
]

PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")
# a Hub repo id: "name" or "namespace/name" (huggingface_hub's rule, slightly simplified)
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.\-]{0,95}(/[A-Za-z0-9][\w.\-]{0,95})?$")
_MAX_SAFETENSORS_HEADER = 100 * 1024 * 1024
#: tolerance of the [0, 1] pixel range check (bf16 rounding of the processor's values stays inside)
PIXEL_RANGE_TOL = 1e-3


# ----------------------------------------------------------------------------------------------- messages
def describe(x: Any) -> str:
    """Short description of a value for error messages (type, shape, dtype / PIL mode and size)."""
    mod = type(x).__module__
    if isinstance(x, np.ndarray):
        return f"a numpy array of shape {x.shape} and dtype {x.dtype}"
    if mod.startswith("torch") and hasattr(x, "shape") and hasattr(x, "dtype"):
        return f"a torch tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    if mod.startswith("PIL") and hasattr(x, "mode") and hasattr(x, "size"):
        return f"a PIL image of mode {x.mode!r} and size {x.size[0]}x{x.size[1]}"
    text = repr(x)
    return f"{type(x).__name__} {text[:60] + '...' if len(text) > 60 else text}"


def _index_text(idx: tuple[int, ...], axis_names: Sequence[str] | None) -> str:
    if axis_names is None or len(axis_names) != len(idx):
        return str(list(idx))
    return ", ".join(f"{name} {i}" for name, i in zip(axis_names, idx))


def check_finite(
    name: str, values: Any, axis_names: Sequence[str] | None = None, dim_names: Sequence[str] | None = None
) -> None:
    """Raise ``ValueError`` when ``values`` holds NaN or inf, naming the count and the first position.

    ``axis_names`` names the axes in the message (e.g. ``("sample", "step", "dim")``); ``dim_names`` names
    the entries of the last axis (e.g. ``ACTION_DIM_NAMES``). Integer and bool arrays pass.
    """
    a = np.asarray(values)
    if a.dtype.kind in "biu":
        return
    if a.dtype.kind not in "fc":
        raise TypeError(f"{name} must be numeric, got {describe(values)}")
    finite = np.isfinite(a)
    if finite.all():
        return
    bad = np.flatnonzero(~finite)
    idx = tuple(int(i) for i in np.unravel_index(bad[0], a.shape))
    where = _index_text(idx, axis_names)
    if dim_names is not None and idx and len(dim_names) == a.shape[-1]:
        where += f" ({dim_names[idx[-1]]})"
    raise ValueError(f"{name} holds {bad.size} NaN/inf value(s); the first is at {where}: {a[idx]}")


#: how far (fraction of the image width / height) a principal point may lie from the image centre where
#: intrinsics are checked against the image size (docs/INPUTS.md, ``spatialvla-dataset convert``)
PRINCIPAL_POINT_MAX_OFFSET = 0.2


def check_principal_point_centred(
    K: Any,
    height: float,
    width: float,
    *,
    name: str = "intrinsic",
    max_offset: float = PRINCIPAL_POINT_MAX_OFFSET,
    opt_out: str | None = None,
) -> None:
    """Refuse intrinsics that belong to another image size than ``height x width`` (pixels).

    Rule: the principal point of every K lies within ``max_offset`` of the image size from the image centre
    (``|cx - W/2| <= max_offset * W`` and ``|cy - H/2| <= max_offset * H``). A real camera's principal point
    is within a few percent of the centre, so a K calibrated at another resolution (e.g. 640 x 480 used on
    128 x 96 images: cx = 320 outside the 128-pixel width; or 128 x 96 used on 640 x 480: cx = 64 far left of
    320) fails, while the K of the same camera at this size passes. ``K`` is ``(3, 3)`` or ``(T, 3, 3)``.

    Raises:
        ValueError: naming the first bad K, its principal point, the image size, the image size it implies
            (``2 cx x 2 cy``), the scale that maps it, and ``opt_out`` (how to accept an off-centre crop).
    """
    k = np.asarray(K, dtype=np.float64).reshape(-1, 3, 3)
    cx, cy = k[:, 0, 2], k[:, 1, 2]
    bad = (np.abs(cx - width / 2) > max_offset * width) | (np.abs(cy - height / 2) > max_offset * height)
    if not bad.any():
        return
    i = int(np.argmax(bad))
    implied_w, implied_h = 2 * cx[i], 2 * cy[i]
    where = f" (frame {i}; {int(bad.sum())} of {len(k)} bad)" if np.ndim(K) == 3 else ""
    hint = f"; an off-centre crop's K: pass {opt_out}" if opt_out else ""
    implied = (
        f"it is the centre of {implied_w:g} x {implied_h:g} images: intrinsics for another resolution? K at "
        f"this size = K with fx, cx scaled by {width:g}/{implied_w:g} and fy, cy by {height:g}/{implied_h:g} "
        f"(if it was calibrated at {implied_w:g} x {implied_h:g})"
        if implied_w > 0 and implied_h > 0
        else "it lies outside the image: intrinsics for another resolution or crop?"
    )
    raise ValueError(
        f"{name}{where}: principal point (cx, cy) = ({cx[i]:g}, {cy[i]:g}) is not near the centre of the "
        f"{width:g} x {height:g} (W x H) images (allowed: within {max_offset:.0%} of the width / height of "
        f"({width / 2:g}, {height / 2:g})); {implied}{hint}"
    )


def positive_int(name: str, value: Any, minimum: int = 1) -> int:
    """``int(value)`` for an integral number >= ``minimum``; ``ValueError`` / ``TypeError`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            value = int(value)
        else:
            raise TypeError(f"{name} must be an integer >= {minimum}, got {describe(value)}")
    if int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {int(value)}")
    return int(value)


# ----------------------------------------------------------------------------------------------- statistics
def _stat_vector(key: str, group: str, field: str, value: Any, dim: int | None) -> np.ndarray:
    where = f"statistics[{key!r}][{group!r}][{field!r}]"
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where} must be a list of numbers, got {describe(value)}") from err
    if dim is not None and arr.shape != (dim,):
        raise ValueError(f"{where} must have {dim} values (one per action dimension), got shape {arr.shape}")
    names = ACTION_DIM_NAMES if dim == len(ACTION_DIM_NAMES) else None
    check_finite(where, arr, axis_names=("dimension",) if arr.ndim == 1 else None, dim_names=names)
    return arr


def check_statistics(key: str, stats: Any, action_dim: int | None = 7) -> None:
    """Validate one released-format statistics entry (DESIGN.md section 7); raise naming key, field and dimension.

    Needs ``stats["action"]["q01"]`` and ``["q99"]`` (``action_dim`` finite values each, ``q01 <= q99``);
    ``mean/std/min/max`` must be finite where present, ``mask`` ``action_dim`` booleans, ``proprio``
    fields finite. ``action_dim=None`` accepts any length (equal across fields).
    """
    if not isinstance(stats, Mapping):
        raise TypeError(f"statistics[{key!r}] must be a dict {{'action': {{'q01', 'q99', 'mask'}}, ...}}, "
                        f"got {describe(stats)}")  # fmt: skip
    action = stats.get("action")
    if not isinstance(action, Mapping) or not {"q01", "q99"} <= set(action):
        have = sorted(action) if isinstance(action, Mapping) else describe(action)
        raise ValueError(f"statistics[{key!r}]['action'] must hold 'q01' and 'q99' (and 'mask'); got {have}")
    dim = action_dim
    if dim is None:
        dim = int(np.asarray(action["q01"]).size)
    q01 = _stat_vector(key, "action", "q01", action["q01"], dim)
    q99 = _stat_vector(key, "action", "q99", action["q99"], dim)
    for field in ("mean", "std", "min", "max"):
        if field in action and action[field] is not None:
            _stat_vector(key, "action", field, action[field], dim)
    inverted = np.flatnonzero(q01 > q99)
    if inverted.size:
        raise ValueError(
            f"statistics[{key!r}]['action']: q01 > q99 in dimension(s) {inverted.tolist()} "
            f"(q01 {q01[inverted].tolist()}, q99 {q99[inverted].tolist()})"
        )
    if "mask" in action and action["mask"] is not None:
        mask = np.asarray(action["mask"])
        if mask.shape != (dim,) or not np.isin(mask, (0, 1, True, False)).all():
            raise ValueError(
                f"statistics[{key!r}]['action']['mask'] must be {dim} booleans, got {action['mask']!r}"
            )
    proprio = stats.get("proprio")
    if isinstance(proprio, Mapping):
        for field in ("mean", "std", "min", "max", "q01", "q99"):
            if proprio.get(field) is not None:
                _stat_vector(key, "proprio", field, proprio[field], None)
    if stats.get("state") is not None:
        check_state_statistics(key, stats["state"])


def check_state_statistics(key: str, state: Any, state_dim: int | None = None) -> int:
    """The ``"state"`` entry (robot-state statistics): ``q01`` / ``q99`` of one length D (``state_dim`` when
    given), finite, ``q01 <= q99``; other fields finite of length D. Returns D."""
    if not isinstance(state, Mapping) or not {"q01", "q99"} <= set(state):
        have = sorted(state) if isinstance(state, Mapping) else describe(state)
        raise ValueError(
            f"statistics[{key!r}]['state'] must hold 'q01' and 'q99' (robot-state quantiles); got {have}"
        )
    dim = int(np.asarray(state["q01"]).size) if state_dim is None else int(state_dim)
    q01 = _stat_vector(key, "state", "q01", state["q01"], dim)
    q99 = _stat_vector(key, "state", "q99", state["q99"], dim)
    for field in ("mean", "std", "min", "max"):
        if state.get(field) is not None:
            _stat_vector(key, "state", field, state[field], dim)
    inverted = np.flatnonzero(q01 > q99)
    if inverted.size:
        raise ValueError(f"statistics[{key!r}]['state']: q01 > q99 in dimension(s) {inverted.tolist()}")
    return dim


# ----------------------------------------------------------------------------------------------- loading
def _offline(hub_kwargs: Mapping[str, Any]) -> bool:
    env = os.environ.get("HF_HUB_OFFLINE", "") or os.environ.get("TRANSFORMERS_OFFLINE", "")
    return bool(hub_kwargs.get("local_files_only")) or env.strip().lower() in ("1", "true", "yes", "on")


def folder_listing(folder: Path, limit: int = 20) -> str:
    """``"a, b, c"`` (at most ``limit`` names) of a folder's entries, for error messages."""
    try:
        names = sorted(p.name + ("/" if p.is_dir() else "") for p in Path(folder).iterdir())
    except OSError:
        return "(unreadable)"
    if not names:
        return "(empty)"
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def require_json_file(folder: Path, name: str, why: str) -> None:
    """``folder / name`` must exist (else FileNotFoundError ``"{folder} has no {name}{why}; it holds: ..."``)
    and parse as JSON (else ValueError naming the file)."""
    path = Path(folder) / name
    if not path.is_file():
        raise FileNotFoundError(f"{folder} has no {name}{why}; it holds: {folder_listing(folder)}")
    try:
        json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"corrupt {path}: {err}") from None


def local_folder(path: Any, what: str, hub_kwargs: Mapping[str, Any] | None = None) -> Path | None:
    """The local folder ``path`` names, or None when it is a Hub repo id to leave to transformers.

    A path that exists locally is local. One that does not is treated as local (and raises
    ``FileNotFoundError`` naming it and the nearest existing parent, immediately, without Hub retries)
    when it cannot be a repo id (absolute, ``./`` / ``../`` / ``~``, several ``/``), when its parent
    folder exists, when it is a ``Path`` object, or offline (``local_files_only`` / ``HF_HUB_OFFLINE``).
    A file where a folder is needed raises ``NotADirectoryError``.
    """
    hub_kwargs = hub_kwargs or {}
    if path is None:
        raise TypeError(f"{what}: pretrained_model_name_or_path is None; pass a checkpoint folder or repo id")
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{what}: expected a folder path or Hub repo id (str), got {describe(path)}")
    text = os.fspath(path)
    p = Path(text).expanduser()
    sub = hub_kwargs.get("subfolder") or ""
    if p.exists():
        if not p.is_dir():
            raise NotADirectoryError(f"{what}: {p} is a file; pass the checkpoint folder that holds it")
        if sub and not (p / sub).is_dir():
            raise FileNotFoundError(f"{what}: {p} has no subfolder {sub!r}; it holds: {folder_listing(p)}")
        return p
    parent = p.parent
    looks_local = (
        not isinstance(path, str)
        or not _REPO_ID.match(text)
        or text.startswith((".", "~"))
        or (str(parent) not in ("", ".") and parent.is_dir())
        or _offline(hub_kwargs)
    )
    if not looks_local:
        return None
    existing = p.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    raise FileNotFoundError(
        f"{what}: the folder {text!r} does not exist (nearest existing parent {existing}, holding: "
        f"{folder_listing(existing)})"
    )


def check_safetensors_file(path: Path) -> None:
    """Raise ``ValueError`` naming ``path`` when it is not a complete safetensors file (header only read).

    Checks the 8-byte header length, that the JSON header parses, and that the file is exactly as long as
    the tensors' byte ranges need (a truncated download or an interrupted save fails here).
    """
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"corrupt safetensors file {path}: {size} bytes, too short for a header")
        n = struct.unpack("<Q", head)[0]
        if n > min(size - 8, _MAX_SAFETENSORS_HEADER):
            raise ValueError(
                f"corrupt or truncated safetensors file {path}: its header claims {n} bytes, the file has {size}"
            )
        raw = f.read(n)
    try:
        header = json.loads(raw)
        ends = [int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"]
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as err:
        raise ValueError(f"corrupt safetensors file {path}: unreadable header ({err})") from None
    need = 8 + n + (max(ends) if ends else 0)
    if need != size:
        state = "truncated" if need > size else "corrupt (trailing bytes)"
        raise ValueError(
            f"{state} safetensors file {path}: the tensors need {need} bytes, the file has {size}"
        )


def check_weights_folder(folder: Path) -> list[Path]:
    """The safetensors weight files of a checkpoint folder, each checked with :func:`check_safetensors_file`.

    ``model.safetensors`` or a ``model.safetensors.index.json`` whose shards all exist. Raises
    ``FileNotFoundError`` naming the folder (and its files) when there are none; pickle files
    (``*.bin``, ``*.pt``, ...) are never loaded and are named in that message.
    """
    folder = Path(folder)
    single, index = folder / "model.safetensors", folder / "model.safetensors.index.json"
    if single.is_file():
        files = [single]
    elif index.is_file():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
            shards = sorted(set(weight_map.values()))
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"corrupt weight index {index}: {err}") from None
        missing = [s for s in shards if not (folder / s).is_file()]
        if missing:
            raise FileNotFoundError(f"{index} names shard(s) {missing} that are not in {folder}")
        files = [folder / s for s in shards]
    else:
        pickles = sorted(p.name for p in folder.iterdir() if p.suffix in PICKLE_SUFFIXES)
        hint = (
            f"; pickle weight files {pickles} are never loaded (unpickling can run code): convert them to "
            "safetensors (e.g. `model.save_pretrained(folder)` in a trusted environment)"
            if pickles
            else ""
        )
        raise FileNotFoundError(
            f"{folder} has no model.safetensors nor model.safetensors.index.json (it holds: "
            f"{folder_listing(folder)}){hint}"
        )
    for f in files:
        check_safetensors_file(f)
    return files


# ----------------------------------------------------------------------------------------------- model inputs
def check_image_inputs(
    config, pixel_values, intrinsic, depth, input_ids=None, extrinsic=None, state=None
) -> None:
    """Validate the image inputs (and ``input_ids``, ``extrinsic``, ``state``) where they enter the model.

    ``pixel_values`` ``(B, 3, S, S)`` float in [0, 1] (S = ``config.vision_config.image_size``), finite;
    ``intrinsic`` ``(B, 3, 3)`` / ``(3, 3)`` a valid pinhole K at the S x S input (required with
    ``config.use_ego3d``; principal point outside the input: a warning); ``depth`` ``(B, 1, S, S)`` finite
    metres in ``[0, MAX_DEPTH_M]``; ``input_ids`` ``(B, L)`` ids in ``[0, text_config.vocab_size)``.
    Several cameras (``config.num_views = V > 1``): ``(B, V, 3, S, S)``, ``(B, V, 3, 3)``, ``(B, V, 1, S, S)``.
    ``extrinsic`` ``(B, V, 4, 4)`` (or ``(B, 4, 4)`` for one view) rigid ``T_robot_from_cam``, required
    exactly when ``config.use_extrinsics``; ``state`` ``(B, config.state_dim)`` finite, required exactly when
    ``config.state_dim > 0``. Shapes are checked without touching the values; the value checks are
    reductions on the inputs' device (one host sync, two with extrinsics or a state).
    """
    size = int(config.vision_config.image_size)
    views = _check_views(config, pixel_values, size)
    if views:  # (B, V, ...): the released per-image rules apply to each of the B * V images
        pixel_values = pixel_values.flatten(0, 1)
        intrinsic = _flatten_views(intrinsic, "intrinsic", pixel_values.shape[0], views, (3, 3))
        depth = _flatten_views(depth, "depth", pixel_values.shape[0], views, (1, size, size))
    _check_image_shapes(config, pixel_values, intrinsic, depth, size)
    b = pixel_values.shape[0] // max(views, 1)
    if input_ids is not None and input_ids.shape[0] != b:
        raise ValueError(f"input_ids has batch size {input_ids.shape[0]}, pixel_values {b}")
    vocab = int(config.text_config.vocab_size)
    flags = _input_flags(pixel_values, intrinsic, depth, input_ids, size, vocab)
    if any(flags):
        _raise_input_problem(flags, pixel_values, intrinsic, depth, input_ids, size, vocab)
    _check_extrinsic(config, extrinsic, b, max(views, 1))
    _check_state(config, state, b)


def _check_views(config, pixel_values, size: int) -> int:
    """0 for the released ``(B, 3, S, S)`` layout of a one-camera model, else the number of views V of
    ``(B, V, 3, S, S)`` (which must equal ``config.num_views``)."""
    want = int(getattr(config, "num_views", 1))
    if not isinstance(pixel_values, torch.Tensor) or pixel_values.ndim != 5:
        if want > 1 and isinstance(pixel_values, torch.Tensor):
            raise ValueError(
                f"this model takes {want} camera views: pixel_values must be (B, {want}, 3, {size}, {size}), got "
                f"{tuple(pixel_values.shape)} (the processor of the model makes them)"
            )
        return 0
    if pixel_values.shape[1] != want:
        raise ValueError(
            f"pixel_values has {pixel_values.shape[1]} views {tuple(pixel_values.shape)} but this model takes "
            f"config.num_views = {want}"
        )
    return want


def _flatten_views(x, name: str, n: int, views: int, tail: tuple):
    """``(B, V, *tail)`` -> ``(B * V, *tail)``; another shape raises naming the expected one."""
    if x is None or not isinstance(x, torch.Tensor):
        return x
    b = n // views
    if tuple(x.shape) != (b, views, *tail):
        raise ValueError(
            f"{name} must have shape {(b, views, *tail)} with {views} camera views, got {tuple(x.shape)}"
        )
    return x.flatten(0, 1)


#: tolerance of the rotation part of an extrinsic: |R^T R - I| and |det R - 1|
RIGID_TOL = 1e-3


def _check_extrinsic(config, extrinsic, b: int, views: int) -> None:
    """``extrinsic`` present exactly when ``config.use_extrinsics``; shape ``(B, V, 4, 4)`` (``(B, 4, 4)``
    for one view); each a finite rigid transform (orthonormal R with det 1, last row [0, 0, 0, 1])."""
    use = bool(getattr(config, "use_extrinsics", False))
    if extrinsic is None:
        if use:
            raise ValueError(
                f"this model places its views in the robot frame (config.use_extrinsics=True): pass extrinsic "
                f"({b}, {views}, 4, 4) T_robot_from_cam"
            )
        return
    if not use:
        raise ValueError(
            "extrinsic was given but this model encodes camera-frame points (config.use_extrinsics=False); "
            "drop it, or train a model with use_extrinsics=True"
        )
    if not isinstance(extrinsic, torch.Tensor):
        raise TypeError(f"extrinsic must be a torch tensor ({b}, {views}, 4, 4), got {describe(extrinsic)}")
    shapes = ((b, views, 4, 4),) if views > 1 else ((b, 1, 4, 4), (b, 4, 4))
    if tuple(extrinsic.shape) not in shapes:
        raise ValueError(
            f"extrinsic must have shape {shapes[0]} (T_robot_from_cam), got {tuple(extrinsic.shape)}"
        )
    T = extrinsic.detach().reshape(-1, 4, 4).to(torch.float64)
    problems = rigid_problems(T)
    if problems is not None:
        raise ValueError(f"extrinsic: {problems}")


def rigid_problems(T) -> str | None:
    """None when every ``(..., 4, 4)`` transform (numpy or torch) is finite and rigid
    (:func:`rigid_transforms_valid`), else what is wrong with the first bad one (its flat index and values)."""
    T = np.asarray(T.detach().cpu() if isinstance(T, torch.Tensor) else T, dtype=np.float64).reshape(-1, 4, 4)
    finite = np.isfinite(T).all(axis=(1, 2))
    good = finite & rigid_transforms_valid(np.where(finite[:, None, None], T, np.eye(4)))
    if good.all():
        return None
    i = int(np.argmax(~good))
    why = "it holds NaN/inf" if not finite[i] else describe_rigid_problem(T[i])
    return f"transform {i} is not a rigid T ({why}): {T[i].tolist()}"


def rigid_transform_problems(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-transform checks of (N, 4, 4) ``T`` (e.g. T_robot_from_cam), in float64.

    Returns (rotation deviation (N,) = max |R^T R - I|, determinant of R (N,), last row exact (N,) bool). The
    rule: deviation and |det - 1| within ``RIGID_TOL``, last row exactly [0, 0, 0, 1] (the one rule of the
    model, the processor and the training data).
    """
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    R = T[:, :3, :3]
    rotation_dev = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    last_row_ok = (T[:, 3, :] == np.array([0.0, 0.0, 0.0, 1.0])).all(axis=1)
    return rotation_dev, np.linalg.det(R), last_row_ok


def rigid_transforms_valid(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) finite -> (N,) bool: True where ``T`` is a rigid transform (``rigid_transform_problems``)."""
    rotation_dev, det, last_row_ok = rigid_transform_problems(T)
    return (rotation_dev <= RIGID_TOL) & (np.abs(det - 1) <= RIGID_TOL) & last_row_ok


def describe_rigid_problem(T: np.ndarray) -> str:
    """Why one (4, 4) ``T`` is not a rigid transform (empty when it is)."""
    rotation_dev, det, last_row_ok = (v[0] for v in rigid_transform_problems(T))
    problems = []
    if not rotation_dev <= RIGID_TOL:
        problems.append(
            f"its rotation block is not orthonormal (max |R^T R - I| = {rotation_dev:.3g} > {RIGID_TOL:g})"
        )
    elif det < 0:
        problems.append(f"its rotation block is a reflection (det {det:.3g}; camera axes are OpenCV's, "
                        "right-handed: x right, y down, z forward)")  # fmt: skip
    elif not abs(det - 1) <= RIGID_TOL:
        problems.append(f"its rotation block has det {det:.6g}, not 1 within {RIGID_TOL:g}")
    if not last_row_ok:
        row = [float(f"{v:.6g}") for v in np.asarray(T, np.float64).reshape(4, 4)[3]]
        problems.append(f"its last row is {row}, not exactly [0, 0, 0, 1]")
    return "; ".join(problems)


def _check_state(config, state, b: int) -> None:
    """``state`` ``(B, config.state_dim)`` finite floats when the model takes a state; refused otherwise."""
    dim = int(getattr(config, "state_dim", 0))
    if state is None:
        if dim:
            raise ValueError(
                f"this model takes the robot state (config.state_dim={dim}): pass state ({b}, {dim})"
            )
        return
    if not dim:
        raise ValueError("state was given but this model takes no robot state (config.state_dim=0); drop it")
    if not isinstance(state, torch.Tensor) or not state.is_floating_point():
        raise TypeError(f"state must be a float torch tensor ({b}, {dim}), got {describe(state)}")
    if tuple(state.shape) != (b, dim):
        raise ValueError(
            f"state must have shape ({b}, {dim}) (config.state_dim={dim}), got {tuple(state.shape)}"
        )
    if not bool(torch.isfinite(state.detach()).all()):
        check_finite("state", state.detach().float().cpu().numpy(), axis_names=("sample", "dim"))


def _check_image_shapes(config, pixel_values, intrinsic, depth, size: int) -> None:
    """Presence, types and shapes of the image inputs (no values read)."""
    if pixel_values is None:
        raise ValueError(
            f"pixel_values (B, 3, {size}, {size}) in [0, 1] are required (the processor's output): the policy "
            "cannot act without an image"
        )
    if intrinsic is None and config.use_ego3d:
        raise ValueError("intrinsic (B, 3, 3) scaled to the model input is required with pixel_values")
    if not isinstance(pixel_values, torch.Tensor):
        raise TypeError(
            f"pixel_values must be a torch tensor (B, 3, {size}, {size}), got {describe(pixel_values)}"
        )
    if pixel_values.ndim != 4 or tuple(pixel_values.shape[1:]) != (3, size, size):
        raise ValueError(
            f"pixel_values must have shape (B, 3, {size}, {size}) (the processor's output), got "
            f"{tuple(pixel_values.shape)}"
        )
    if not pixel_values.is_floating_point():
        raise TypeError(
            f"pixel_values must be floating point in [0, 1], got {pixel_values.dtype} (uint8 pixels? use the "
            "processor, which rescales by 1/255)"
        )
    b = pixel_values.shape[0]
    if intrinsic is not None:  # None only reaches here for a use_ego3d=False model
        if not isinstance(intrinsic, torch.Tensor):
            raise TypeError(f"intrinsic must be a torch tensor (B, 3, 3), got {describe(intrinsic)}")
        if tuple(intrinsic.shape) not in ((b, 3, 3), (3, 3)):
            raise ValueError(f"intrinsic must have shape ({b}, 3, 3) or (3, 3), got {tuple(intrinsic.shape)}")
    if depth is not None:
        if not isinstance(depth, torch.Tensor):
            raise TypeError(
                f"depth must be a torch tensor (B, 1, {size}, {size}) in metres, got {describe(depth)}"
            )
        if tuple(depth.shape) != (b, 1, size, size):
            raise ValueError(
                f"depth must have shape ({b}, 1, {size}, {size}) (metres, the processor's output), got "
                f"{tuple(depth.shape)}"
            )
        if not depth.is_floating_point():
            raise TypeError(f"depth must be floating point metres, got {depth.dtype} (millimetres? the "
                            "processor converts with depth_unit='mm')")  # fmt: skip


def _input_flags(pixel_values, intrinsic, depth, input_ids, size: int, vocab: int) -> list[bool]:
    """``[pixels bad, K bad, principal point outside, depth bad, ids bad]``: a few reductions on the
    inputs' device and one device-to-host copy (comparisons with NaN are False, so NaN counts as bad)."""
    with torch.no_grad():
        dev = pixel_values.device
        if intrinsic is None:  # only a use_ego3d=False model accepts none
            k_checks = torch.ones(2, dtype=torch.bool, device=dev)
        else:
            k = intrinsic.detach().reshape(-1, 3, 3).to(device=dev, dtype=torch.float32)
            c_lo, c_hi = _principal_point_bounds(dev, size)
            inside = ((k.reshape(-1, 9) >= c_lo) & (k.reshape(-1, 9) <= c_hi)).all()
            k_checks = torch.stack([intrinsics_valid(k).all(), inside])
        parts = [torch.stack(torch.aminmax(pixel_values.detach())).float(), k_checks]
        if depth is not None:
            parts.append(torch.stack(torch.aminmax(depth.detach())).float().to(dev))
        if input_ids is not None:
            parts.append(torch.stack(torch.aminmax(input_ids.detach())).float().to(dev))
        values = torch.cat([t.float() for t in parts]).tolist()
    p_lo, p_hi, k_good, centre_good = values[:4]
    rest = values[4:]
    depth_bad = ids_bad = False
    if depth is not None:
        d_lo, d_hi = rest[:2]
        depth_bad = not (d_lo >= 0 and d_hi <= MAX_DEPTH_M)
        rest = rest[2:]
    if input_ids is not None:
        ids_bad = not (rest[0] >= 0 and rest[1] < vocab)
    pixels_bad = not (p_lo >= -PIXEL_RANGE_TOL and p_hi <= 1 + PIXEL_RANGE_TOL)
    return [pixels_bad, not k_good, not centre_good, depth_bad, ids_bad]


#: (device, input size) -> element bounds of a valid flattened K (built once per device and size)
_K_BOUNDS: dict[tuple[str, int], tuple[torch.Tensor, torch.Tensor]] = {}


def _principal_point_bounds(device, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Element bounds ``(c_lo, c_hi)`` (each ``(9,)`` float32) of a flattened K whose principal point lies
    inside the ``size`` x ``size`` input (the pinhole rule itself: ``ego3d.intrinsics_valid``)."""
    key = (str(device), int(size))
    if key not in _K_BOUNDS:
        inf = float("inf")
        bounds = (
            [-inf, -inf, 0.0, -inf, -inf, 0.0, -inf, -inf, -inf],
            [inf, inf, float(size), inf, inf, float(size), inf, inf, inf],
        )
        _K_BOUNDS[key] = tuple(torch.tensor(v, dtype=torch.float32, device=device) for v in bounds)
    return _K_BOUNDS[key]


def _raise_input_problem(flags, pixel_values, intrinsic, depth, input_ids, size: int, vocab: int) -> None:
    """Slow path of :func:`check_image_inputs`: the detailed message (or the principal-point warning)."""

    pixels_bad, k_bad, outside, depth_bad, ids_bad = flags
    if pixels_bad:
        _raise_pixel_problem(pixel_values)
    if k_bad:
        validate_intrinsics(intrinsic, name="intrinsic")  # the geometry module names the K problem
        raise ValueError(f"intrinsic is not a valid pinhole K: {intrinsic.tolist()}")  # pragma: no cover
    if depth_bad:
        _raise_depth_problem(depth)
    if ids_bad:
        lo, hi = int(input_ids.min()), int(input_ids.max())
        raise ValueError(
            f"input_ids must lie in [0, {vocab}) (the model's vocabulary), got min {lo}, max {hi}"
        )
    if outside:
        validate_intrinsics(intrinsic, size, size, name="intrinsic (scaled to the model input)")


def _first_non_finite(name: str, values: torch.Tensor, axes: str, hint: str = "") -> None:
    finite = torch.isfinite(values)
    if not bool(finite.all()):
        idx = tuple(int(i) for i in torch.nonzero(~finite)[0])
        raise ValueError(
            f"{name} hold{'s' if name == 'depth' else ''} {int((~finite).sum())} NaN/inf value(s); the first at "
            f"({axes}) = {idx}{hint}"
        )


def _raise_pixel_problem(pixel_values: torch.Tensor) -> None:
    pv = pixel_values.detach().float()
    _first_non_finite("pixel_values", pv, "batch, channel, row, col")
    lo, hi = float(pv.min()), float(pv.max())
    if hi > 1 + PIXEL_RANGE_TOL:
        hint = "0..255 pixels? divide by 255, or use the processor" if hi > 2 else "rescale to [0, 1]"
    else:
        hint = (
            "already normalised to [-1, 1]? pass the processor's pixel_values (the model normalises "
            "with mean = std = 0.5 itself)"
        )
    raise ValueError(f"pixel_values must lie in [0, 1] (RGB / 255), got min {lo:g}, max {hi:g}: {hint}")


def _raise_depth_problem(depth: torch.Tensor) -> None:
    d = depth.detach().float()
    _first_non_finite("depth", d, "batch, 0, row, col", "; mark missing readings with 0 (the processor does)")
    lo, hi = float(d.min()), float(d.max())
    if lo < 0:
        raise ValueError(f"depth must be >= 0 metres (0 = no reading), got min {lo:g}")
    raise ValueError(
        f"depth reaches {hi:g} m (limit {MAX_DEPTH_M:g} m): millimetres? convert to metres (the processor "
        "does with depth_unit='mm')"
    )


def check_text_only_ids(config, input_ids: torch.Tensor) -> None:
    """A prefill without pixel_values: ``(B, L)`` integer ids in the vocabulary and no ``<image>`` token (it
    would be embedded as text, silently: the model would act without seeing an image)."""
    if input_ids.is_floating_point() or input_ids.ndim != 2:
        raise ValueError(f"input_ids must be integer ids (B, L), got {describe(input_ids)}")
    vocab = config.text_config.vocab_size
    lo, hi = torch.aminmax(input_ids.detach())
    n_image, lo, hi = torch.stack([(input_ids == config.image_token_index).sum(), lo, hi]).tolist()
    if lo < 0 or hi >= vocab:
        raise ValueError(
            f"input_ids must lie in [0, {vocab}) (the model's vocabulary), got min {lo}, max {hi}"
        )
    if n_image:
        raise ValueError(
            f"input_ids hold {n_image} <image> tokens but pixel_values is None: pass pixel_values (B, 3, S, S) "
            "in [0, 1] and intrinsic from the processor"
        )


def check_predict_arguments(
    input_ids, attention_mask, token_type_ids, max_new_tokens, unconstrained, compile
):
    """Types and shapes of ``predict_action``'s prompt arguments (no values read)."""
    if not isinstance(input_ids, torch.Tensor) or input_ids.ndim != 2 or input_ids.is_floating_point():
        raise ValueError(
            f"input_ids must be an integer tensor (B, L) from the processor, got {describe(input_ids)}"
        )
    for name, value in (("attention_mask", attention_mask), ("token_type_ids", token_type_ids)):
        if value is not None and (not isinstance(value, torch.Tensor) or value.shape != input_ids.shape):
            raise ValueError(
                f"{name} must be a tensor of input_ids' shape {tuple(input_ids.shape)}, got {describe(value)}"
            )
    if max_new_tokens is not None:
        if not unconstrained:
            raise ValueError(
                "max_new_tokens is only used with unconstrained=True; constrained decoding always makes "
                "num_steps * tokens_per_step tokens (set num_steps instead)"
            )
        positive_int("max_new_tokens", max_new_tokens)
    if not isinstance(compile, (bool, dict)):
        raise TypeError(
            f"compile must be True / False or a dict of torch.compile options, got {describe(compile)}"
        )


def left_padded_prompt_mask(input_ids: torch.Tensor, attention_mask: torch.Tensor | None) -> torch.Tensor:
    """``(B, L)`` int64 prompt mask on the ids' device (all ones without one); the prompts must be left
    padded (the last position of every row real), else ``ValueError``."""
    if attention_mask is None:
        return torch.ones_like(input_ids, dtype=torch.long)
    mask = attention_mask.to(device=input_ids.device, dtype=torch.long)
    if not bool(mask[:, -1].all()):
        raise ValueError("predict_action needs left-padded prompts (the last position of every row real)")
    return mask
