"""The action-token layout: which absolute token ids each position of an action step may emit.

A ``trust_remote_code`` Hub file (imports only numpy, torch and ``conventions``). The layout is ids, not a
tokenizer: the action tokenizer builds it (``tokenizer.token_layout(action_token_begin_idx)``), the
processor exposes it, the config stores it (``config.action_token_layout``) and the model, trainer and Hub
export read it (docs/DESIGN.md section 4 for the slots, section 6 for the sequence).

Every agreement check between two sources of a layout (config vs processor, a folder's bin policy vs
``config.json``, a layout vs a vocabulary or vs the action-token range) goes through
:func:`check_token_layout`, which lists every problem at once and names both sides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from .conventions import ACTION_DIM_NAMES

__all__ = [
    "GRID_SLOT_NAMES",
    "LINEAR_SLOT_NAMES",
    "ActionTokenLayout",
    "ActionTokenizer",
    "check_token_layout",
]

#: slot names of the adaptive grids (3 tokens per step) and of the linear baseline (7 tokens per step)
GRID_SLOT_NAMES = ("translation", "rotation", "gripper")
LINEAR_SLOT_NAMES = ACTION_DIM_NAMES


def _as_range(pair: Any, where: str) -> tuple[int, int]:
    """``(lo, hi)`` -> a validated half-open int range ``0 <= lo < hi``."""
    try:
        lo, hi = (int(v) for v in pair)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where} must be a (lo, hi) pair of ints, got {pair!r}") from err
    if not 0 <= lo < hi:
        raise ValueError(f"{where} must satisfy 0 <= lo < hi, got ({lo}, {hi})")
    return lo, hi


@dataclass(frozen=True, eq=False)
class ActionTokenLayout:
    """Which absolute token ids each position of an action step may emit.

    A step is ``k = tokens_per_step`` tokens; token ``j`` of a chunk belongs to slot ``j % k`` and must lie
    in that slot's half-open id range ``slot_ranges[j % k] = (lo, hi)``. Two slots' ranges are either
    identical (the linear baseline: 7 slots share the same 256 ids) or disjoint (the adaptive grids:
    translation / rotation / gripper). The action tokenizer owns it (``tokenizer.token_layout(begin)``),
    the processor exposes it (``processor.action_token_layout``), the config stores it
    (``config.action_token_layout``, a dict) and the model, trainer and Hub export read it from there.

    Args:
        slot_names: ``(k,)`` unique names, e.g. ``("translation", "rotation", "gripper")``.
        slot_ranges: ``(k,)`` absolute ``(lo, hi)`` id ranges.
    """

    slot_names: tuple[str, ...]
    slot_ranges: tuple[tuple[int, int], ...]

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.slot_names)
        ranges = tuple(_as_range(r, f"slot_ranges[{i}]") for i, r in enumerate(self.slot_ranges))
        if not ranges:
            raise ValueError("an action-token layout needs at least one slot")
        if len(names) != len(ranges):
            raise ValueError(f"got {len(names)} slot_names {list(names)} for {len(ranges)} slot_ranges")
        if len(set(names)) != len(names) or not all(names):
            raise ValueError(f"slot_names must be unique and non-empty, got {list(names)}")
        for i, a in enumerate(ranges):
            for j, b in enumerate(ranges[:i]):
                if a != b and a[0] < b[1] and b[0] < a[1]:
                    raise ValueError(
                        f"slots {names[j]!r} {b} and {names[i]!r} {a} overlap partially; two slots must "
                        "share the same ids or none"
                    )
        object.__setattr__(self, "slot_names", names)
        object.__setattr__(self, "slot_ranges", ranges)

    def __eq__(self, other: object) -> bool:
        """Equal content (also across copies of this module, e.g. a checkpoint's remote-code files)."""
        if not all(hasattr(other, a) for a in ("slot_names", "slot_ranges")):
            return NotImplemented
        return (self.slot_names, self.slot_ranges) == (tuple(other.slot_names), tuple(other.slot_ranges))

    def __hash__(self) -> int:
        return hash((self.slot_names, self.slot_ranges))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_offsets(
        cls, offset_ranges: Sequence[Sequence[int]], action_token_begin_idx: int, slot_names: Sequence[str]
    ) -> ActionTokenLayout:
        """From tokenizer offsets (``tokenizer.slot_ranges``) and the absolute id of offset 0."""
        b = int(action_token_begin_idx)
        return cls(tuple(slot_names), tuple((int(lo) + b, int(hi) + b) for lo, hi in offset_ranges))

    @classmethod
    def from_slot_sizes(
        cls,
        slot_sizes: Sequence[int],
        action_token_begin_idx: int,
        slot_names: Sequence[str] = GRID_SLOT_NAMES,
    ) -> ActionTokenLayout:
        """Contiguous slots of the given sizes starting at ``action_token_begin_idx`` (legacy
        ``config.action_slot_sizes``)."""
        stops = np.cumsum([int(s) for s in slot_sizes]).tolist()
        starts = [0, *stops[:-1]]
        return cls.from_offsets(list(zip(starts, stops)), action_token_begin_idx, slot_names)

    @classmethod
    def released_split(cls, num_action_tokens: int, action_token_begin_idx: int) -> ActionTokenLayout:
        """The released convention when nothing says otherwise: gripper 2 tokens, the rest split evenly
        between translation and rotation (8194 -> 4096 / 4096 / 2)."""
        n_t = (int(num_action_tokens) - 2) // 2
        return cls.from_slot_sizes((n_t, int(num_action_tokens) - 2 - n_t, 2), action_token_begin_idx)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | ActionTokenLayout) -> ActionTokenLayout:
        """Inverse of :meth:`to_dict`; an instance is returned unchanged, and a layout object of another
        copy of this module (a checkpoint's remote-code files) is converted."""
        if isinstance(data, ActionTokenLayout):
            return data
        if hasattr(data, "slot_names") and hasattr(data, "slot_ranges"):
            return cls(tuple(data.slot_names), tuple(tuple(r) for r in data.slot_ranges))
        if not isinstance(data, Mapping) or not {"slot_names", "slot_ranges"} <= set(data):
            raise ValueError(
                f"an action-token layout dict needs 'slot_names' and 'slot_ranges'; got {data!r}"
            )
        return cls(tuple(data["slot_names"]), tuple(tuple(r) for r in data["slot_ranges"]))

    def to_dict(self) -> dict[str, Any]:
        """JSON form stored in ``config.json`` (``action_token_layout``)."""
        return {"slot_names": list(self.slot_names), "slot_ranges": [list(r) for r in self.slot_ranges]}

    # ------------------------------------------------------------------ properties
    @property
    def tokens_per_step(self) -> int:
        return len(self.slot_ranges)

    @property
    def slot_sizes(self) -> tuple[int, ...]:
        return tuple(hi - lo for lo, hi in self.slot_ranges)

    @property
    def id_span(self) -> tuple[int, int]:
        """``(min lo, max hi)``: the smallest id range holding every slot."""
        return min(lo for lo, _ in self.slot_ranges), max(hi for _, hi in self.slot_ranges)

    def describe(self) -> str:
        """``"translation [1239, 1303) | rotation [1303, 1367) | gripper [1367, 1369)"``."""
        return " | ".join(f"{n} [{lo}, {hi})" for n, (lo, hi) in zip(self.slot_names, self.slot_ranges))

    def offset_ranges(self, action_token_begin_idx: int) -> tuple[tuple[int, int], ...]:
        """Slot ranges relative to ``action_token_begin_idx`` (tokenizer offsets)."""
        b = int(action_token_begin_idx)
        return tuple((lo - b, hi - b) for lo, hi in self.slot_ranges)

    # ------------------------------------------------------------------ checks
    def check_matches(
        self, other: ActionTokenLayout | None, self_name: str, other_name: str, hint: str = ""
    ) -> None:
        """Raise ``ValueError`` naming both sides when ``other`` is a different layout (None: no check)."""
        check_token_layout(self, self_name, expected=other, expected_name=other_name, hint=hint)

    def check_within(self, vocab_size: int, what: str = "the vocabulary") -> None:
        """Raise ``ValueError`` when a slot range exceeds ``[0, vocab_size)``."""
        check_token_layout(self, "", vocab_size=vocab_size, vocab_name=what)

    def check_ids(self, token_ids: np.ndarray) -> None:
        """Raise ``ValueError`` naming every ``(batch, step, slot)`` of ``token_ids (B, T*k)`` (absolute
        ids) outside its slot's range (first 10 listed)."""
        ids = np.asarray(token_ids, dtype=np.int64)
        k = self.tokens_per_step
        steps = ids.reshape(ids.shape[0], -1, k)
        bounds = np.asarray(self.slot_ranges, dtype=np.int64)  # (k, 2)
        bad = (steps < bounds[:, 0]) | (steps >= bounds[:, 1])
        if not bad.any():
            return
        where = np.argwhere(bad)
        items = [
            f"(batch {b}, step {t}, {self.slot_names[s]}: id {steps[b, t, s]} not in "
            f"[{bounds[s, 0]}, {bounds[s, 1]}))"
            for b, t, s in where[:10].tolist()
        ]
        more = f" and {len(where) - 10} more" if len(where) > 10 else ""
        raise ValueError(
            f"{len(where)} action token ids outside their slot: {', '.join(items)}{more}; "
            "use on_invalid='clip' for the original implementation's lenient clipping"
        )

    # ------------------------------------------------------------------ tensors
    def allowed_mask(self, vocab_size: int, device: Any = None) -> torch.Tensor:
        """``(k, vocab_size)`` bool: row ``s`` is True on the ids slot ``s`` may emit."""
        self.check_within(vocab_size)
        ids = torch.arange(int(vocab_size), device=device)
        bounds = torch.tensor(self.slot_ranges, dtype=torch.int64, device=device)  # (k, 2)
        return (ids[None] >= bounds[:, :1]) & (ids[None] < bounds[:, 1:])

    def target_bounds(self, token_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per id of ``token_ids (N,)``: ``(lo, hi)`` of the slot range holding it, ``(-1, -1)`` for ids in
        no slot (two slots holding an id share the range, so the range is unique). Two ``(N,)`` int64."""
        unique = sorted(set(self.slot_ranges))  # disjoint and sorted
        starts = torch.tensor([lo for lo, _ in unique], dtype=torch.int64, device=token_ids.device)
        stops = torch.tensor([hi for _, hi in unique], dtype=torch.int64, device=token_ids.device)
        ids = token_ids.to(torch.int64)
        which = (torch.bucketize(ids, starts, right=True) - 1).clamp_min(0)  # last range starting <= id
        inside = (ids >= starts[which]) & (ids < stops[which])
        minus_one = torch.full_like(ids, -1)
        return torch.where(inside, starts[which], minus_one), torch.where(inside, stops[which], minus_one)


def check_token_layout(
    layout: ActionTokenLayout,
    name: str,
    *,
    expected: ActionTokenLayout | None = None,
    expected_name: str = "",
    vocab_size: int | None = None,
    vocab_name: str = "the vocabulary",
    action_tokens: tuple[int, int] | None = None,
    num_action_tokens: int | None = None,
    hint: str = "",
) -> None:
    """The one cross-check of an action-token layout; ``ValueError`` listing every problem, naming both sides.

    Args:
        layout: the layout checked, called ``name`` in the message (e.g. "the processor (bin_policy)"; ""
            leaves it unnamed).
        expected: another source's layout (None: not compared), called ``expected_name``.
        vocab_size: every slot must lie in ``[0, vocab_size)`` of ``vocab_name``.
        action_tokens: ``(action_token_begin_idx, spatial_token_num)``: every slot must lie in the action
            tokens ``[begin, begin + spatial_token_num)``.
        num_action_tokens: the action-token count the layout's owner declares (e.g. a folder's bin policy
            vocabulary); must equal ``action_tokens[1]`` (the config's ``spatial_token_num``).
        hint: appended to the message (what to do about it).
    """
    problems = []
    if expected is not None and expected != layout:
        problems.append(f"action-token layouts disagree: {name} has {layout.describe()}, {expected_name} has "
                        f"{expected.describe()}")  # fmt: skip
    lo, hi = layout.id_span
    of = f" of {name}" if name else ""
    if vocab_size is not None and hi > int(vocab_size):
        problems.append(f"action-token layout {layout.describe()}{of} exceeds {vocab_name} of "
                        f"{int(vocab_size)} ids")  # fmt: skip
    if action_tokens is not None:
        begin, count = (int(v) for v in action_tokens)
        if lo < begin or hi > begin + count:
            problems.append(f"action_token_layout {layout.describe()}{of} must lie in the action tokens "
                            f"[{begin}, {begin + count}) (action_token_begin_idx={begin}, "
                            f"spatial_token_num={count})")  # fmt: skip
        if num_action_tokens is not None and int(num_action_tokens) != count:
            problems.append(f"{name} has {int(num_action_tokens)} action tokens, {expected_name or 'the config'} "
                            f"has spatial_token_num={count}")  # fmt: skip
    if problems:
        raise ValueError("; ".join(problems) + (f"; {hint}" if hint else ""))


# ----------------------------------------------------------------------------------------------- offsets
def _check_index_dtype(indices: Any) -> None:
    if isinstance(indices, torch.Tensor):
        if indices.dtype.is_floating_point or indices.dtype.is_complex or indices.dtype == torch.bool:
            raise TypeError(f"indices must be an integer tensor, got {indices.dtype}")
    elif not np.issubdtype(indices.dtype, np.integer):
        raise TypeError(f"indices must be integers, got dtype {indices.dtype}")


def _slot_bounds(slot_ranges: tuple[tuple[int, int], ...], like: Any) -> tuple[Any, Any]:
    lows = [lo for lo, _ in slot_ranges]
    highs = [hi - 1 for _, hi in slot_ranges]
    if isinstance(like, torch.Tensor):
        return (
            torch.tensor(lows, dtype=torch.int64, device=like.device),
            torch.tensor(highs, dtype=torch.int64, device=like.device),
        )
    return np.asarray(lows, dtype=np.int64), np.asarray(highs, dtype=np.int64)


def check_slot_offsets(indices: Any, slot_ranges: tuple[tuple[int, int], ...], on_invalid: str) -> Any:
    """Check tokenizer offsets ``indices (..., S)`` (numpy or torch) against the per-slot offset ranges
    ``slot_ranges`` (S half-open ``(lo, hi)``); returns int64 indices (clipped if asked), same type.

    ``on_invalid="raise"``: ``ValueError`` naming the positions; ``"clip"``: clamp every index into its
    own slot's range (the authors' lenient rule, e.g. a rotation id below the rotation block becomes
    the first rotation token, a gripper id above it becomes "open").
    """
    if on_invalid not in ("raise", "clip"):
        raise ValueError(f"on_invalid must be 'raise' or 'clip', got {on_invalid!r}")
    n_slots = len(slot_ranges)
    if indices.shape[-1:] != (n_slots,):
        raise ValueError(f"indices must have shape (..., {n_slots}), got {tuple(indices.shape)}")
    _check_index_dtype(indices)
    low, high = _slot_bounds(slot_ranges, indices)
    flat = indices.reshape(-1, n_slots)
    if isinstance(indices, torch.Tensor):
        indices = indices.to(torch.int64)
        if on_invalid == "clip":
            return torch.maximum(torch.minimum(indices, high), low)
        if flat.shape[0] == 0:
            return indices
        col_min, col_max = torch.aminmax(flat, dim=0)  # one cheap reduction, then a single sync
        if bool(((col_min >= low) & (col_max <= high)).all()):
            return indices
        invalid = (indices < low) | (indices > high)
        raise ValueError(_invalid_message(invalid.cpu().numpy(), slot_ranges))
    indices = indices.astype(np.int64, copy=False)
    if on_invalid == "clip":
        return np.clip(indices, low, high)
    if flat.shape[0] == 0 or all(
        flat[:, j].min() >= low[j] and flat[:, j].max() <= high[j] for j in range(n_slots)
    ):  # per-column strided reductions: much faster than an axis-0 reduction over (N, 3)
        return indices
    invalid = (indices < low) | (indices > high)
    raise ValueError(_invalid_message(invalid, slot_ranges))


def _invalid_message(invalid: np.ndarray, slot_ranges: tuple[tuple[int, int], ...]) -> str:
    where = [tuple(int(i) for i in row) for row in np.argwhere(invalid)[:20]]
    more = f" (+{int(invalid.sum()) - 20} more)" if invalid.sum() > 20 else ""
    return (
        f"{int(invalid.sum())} index/indices outside their slot's range at positions {where}{more}; "
        f"slot ranges (half-open) are {list(slot_ranges)}; pass on_invalid='clip' to clamp them"
    )


@runtime_checkable
class ActionTokenizer(Protocol):
    """What every action tokenizer provides (``SpatialActionTokenizer``, ``LinearActionTokenizer``).

    A tokenizer maps normalised actions ``(..., 7)`` to ``tokens_per_step`` offsets per step (token id =
    offset + ``action_token_begin_idx``) and back; slot ``s`` of a step emits the offsets
    ``slot_ranges[s] = (lo, hi)``; ``bin_policy`` / ``action_config`` are what ``processor_config.json``
    stores to rebuild it (``build_action_tokenizer``).
    """

    #: k, the tokens of one action step (3 for the adaptive grids, 7 for the linear baseline)
    tokens_per_step: int
    #: (k,) slot names, in step order
    slot_names: tuple[str, ...]

    @property
    def vocab_size(self) -> int:
        """V, the number of action tokens (offsets 0 .. V-1)."""

    @property
    def slot_ranges(self) -> tuple[tuple[int, int], ...]:
        """(k,) half-open offset ranges ``(lo, hi)``, one per slot."""

    @property
    def bin_policy(self) -> dict[str, Any]:
        """The ``processor_config.json`` ``bin_policy`` entry (JSON-serialisable)."""

    @property
    def action_config(self) -> dict[str, Any]:
        """The ``processor_config.json`` ``action_config`` entry (JSON-serialisable)."""

    def encode(self, actions_norm: Any) -> Any:
        """Normalised actions ``(..., 7)`` (numpy or torch) -> int64 offsets ``(..., k)``, same type."""

    def decode(self, indices: Any, on_invalid: str = "raise", dtype: Any = None) -> Any:
        """Offsets ``(..., k)`` -> normalised actions ``(..., 7)`` at bin centres, same type as ``indices``."""

    def token_layout(self, action_token_begin_idx: int) -> ActionTokenLayout:
        """The :class:`ActionTokenLayout` of these slots with offset 0 at ``action_token_begin_idx``."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable state (``from_dict`` of the class rebuilds an equal tokenizer)."""
