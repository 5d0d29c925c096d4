"""Boundary checks shared by the processor, model, policy, data and training code (see docs/INPUTS.md).

Every check runs once, where a user's value enters, is vectorised, and raises with a message that names
the argument, what was received and what is accepted. Loading helpers fail fast on local paths that do not
exist (no Hub retries), name corrupt ``safetensors`` files from their header alone, and refuse pickle
weight files.

A ``trust_remote_code`` Hub file: it imports only the standard library and numpy.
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

__all__ = [
    "ACTION_DIM_NAMES",
    "check_finite",
    "check_safetensors_file",
    "check_statistics",
    "check_weights_folder",
    "describe",
    "folder_listing",
    "local_folder",
    "positive_int",
]

ACTION_DIM_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")
# a Hub repo id: "name" or "namespace/name" (huggingface_hub's rule, slightly simplified)
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.\-]{0,95}(/[A-Za-z0-9][\w.\-]{0,95})?$")
_MAX_SAFETENSORS_HEADER = 100 * 1024 * 1024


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
