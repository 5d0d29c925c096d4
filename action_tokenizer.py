"""Action tokenizers for SpatialVLA: adaptive Gaussian action grids and a linear baseline.

This is a ``trust_remote_code`` Hub file: it imports only the standard library, numpy, torch and (relatively)
``conventions`` and ``token_layout``, so it can be copied into a checkpoint folder next to the model files.
It holds what inference needs (a checkpoint's edges are loaded, never recomputed); fitting grids to data
lives in ``spatialvla.train.grids``.

Conventions (docs/DESIGN.md section 4)
--------------------------------------
* ``actions_norm`` are normalised actions ``(..., 7)`` = ``(x, y, z, roll, pitch, yaw, gripper)``.
  Every component is **clipped to [-1, 1]** before tokenisation (so values beyond the range land in
  the border bins); NaN/inf raise ``ValueError`` naming the offending rows.
* Translation is converted to polar form ``theta = atan2(sqrt(x^2 + y^2), z)`` in ``[0, pi]``,
  ``phi = atan2(y, x)`` in ``[-pi, pi]``, ``r = sqrt(x^2 + y^2 + z^2)`` in ``[0, sqrt(3)]``
  (or kept as ``x, y, z`` in ``[-1, 1]`` with ``use_spherical=False``).
* Bin assignment (identical to the authors' ``np.digitize(v, edges) - 1`` clipped to ``[0, M-1]``):
  bins are left-closed ``[e_i, e_{i+1})``; a value equal to an interior edge goes to the upper bin;
  the last bin also takes everything ``>= e_M`` and the first everything ``< e_1``.
* Offsets (token id = offset + ``action_token_begin_idx``): the "Token layout" section of
  docs/ARCHITECTURE.md (translation, rotation, gripper cells; gripper close ``< 0.5`` / open ``>= 0.5``).
* Decoding returns bin midpoints (translation midpoints in theta/phi/r, converted to xyz and clipped
  to [-1, 1]); gripper close -> 0, open -> 1. An index outside its slot's range raises
  ``ValueError`` (``on_invalid="raise"``) or is clamped into that slot's range (``"clip"``, the
  authors' lenient rule: e.g. any id below the rotation block decodes as the first rotation cell).
* Edges: strictly increasing per variable, from the checkpoint's ``bin_policy`` (how Gaussian and
  quantile edges are fitted: ``spatialvla.train.grids``).
* Spatial embedding adaptation (:meth:`SpatialActionTokenizer.adapt_embeddings`): separable
  trilinear interpolation over the old cell centroids (normalised to [0, 1] per axis, range ends as
  replicate-padded extra nodes), in token-layout order, for input embeddings and lm_head rows alike.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from functools import partial
from typing import Any

import numpy as np
import torch

from .conventions import GRIPPER_INDEX, GRIPPER_OPEN_THRESHOLD, ROTATION_NAMES, TRANSLATION_NAMES
from .token_layout import GRID_SLOT_NAMES, LINEAR_SLOT_NAMES, ActionTokenLayout, check_slot_offsets

__all__ = [
    "DEFAULT_NUM_BINS",
    "GRID_DISTRIBUTIONS",
    "GRID_SLOT_NAMES",
    "LINEAR_SLOT_NAMES",
    "VARIABLE_RANGES",
    "LinearActionTokenizer",
    "SpatialActionTokenizer",
    "build_action_tokenizer",
    "clipped_actions",
    "is_strictly_increasing",
    "parse_num_bins",
    "polar_to_xyz",
    "uniform_edges",
    "xyz_to_polar",
]

SQRT3 = math.sqrt(3.0)
#: value range [lo, hi] of every grid variable (normalised action space)
VARIABLE_RANGES: dict[str, tuple[float, float]] = {
    "theta": (0.0, math.pi),
    "phi": (-math.pi, math.pi),
    "r": (0.0, SQRT3),
    "x": (-1.0, 1.0),
    "y": (-1.0, 1.0),
    "z": (-1.0, 1.0),
    "roll": (-1.0, 1.0),
    "pitch": (-1.0, 1.0),
    "yaw": (-1.0, 1.0),
}
SPHERICAL_NAMES = ("theta", "phi", "r")
CARTESIAN_NAMES = TRANSLATION_NAMES

#: the released resolution (DESIGN.md section 4): 16*32*8 + 16*16*16 + 2 = 8194 tokens
DEFAULT_NUM_BINS: dict[str, Any] = {
    "translation": {"theta_bins": 16, "phi_bins": 32, "r_bins": 8},
    "rotation": {"roll_bins": 16, "pitch_bins": 16, "yaw_bins": 16},
    "gripper": 2,
    "total": 8194,
}

#: how the edges of :class:`SpatialActionTokenizer` grids were made (``action_config["distribution"]``)
GRID_DISTRIBUTIONS = ("gaussian", "uniform", "quantile")


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------
def _translation_names(use_spherical: bool) -> tuple[str, str, str]:
    return SPHERICAL_NAMES if use_spherical else CARTESIAN_NAMES


def parse_num_bins(num_bins: Mapping | None, use_spherical: bool) -> dict[str, int]:
    """``action_config["num_bins"]``-format dict -> ``{variable name: bins}`` (6 entries).

    Translation keys are taken in order (theta, phi, r) or (x, y, z); for ``use_spherical=False``
    both ``x_bins/y_bins/z_bins`` and the positional ``theta_bins/phi_bins/r_bins`` are accepted.
    """
    num_bins = DEFAULT_NUM_BINS if num_bins is None else num_bins
    gripper = int(num_bins.get("gripper", 2))
    if gripper != 2:
        raise ValueError(f"the gripper has exactly 2 tokens (close/open), got gripper={gripper}")
    out: dict[str, int] = {}
    trans = num_bins["translation"]
    for pos, name in enumerate(_translation_names(use_spherical)):
        key = f"{name}_bins"
        if key not in trans:
            key = f"{SPHERICAL_NAMES[pos]}_bins" if use_spherical is False else key
        out[name] = int(trans[key])
    for name in ROTATION_NAMES:
        out[name] = int(num_bins["rotation"][f"{name}_bins"])
    for name, m in out.items():
        if m < 1:
            raise ValueError(f"{name}: number of bins must be >= 1, got {m}")
    if "total" in num_bins:
        names = list(out)
        total = math.prod(out[n] for n in names[:3]) + math.prod(out[n] for n in names[3:]) + 2
        if int(num_bins["total"]) != total:
            raise ValueError(f"num_bins['total']={num_bins['total']} but the grids give {total}")
    return out


def uniform_edges(lo: float, hi: float, num_bins: int) -> np.ndarray:
    """``num_bins + 1`` equally spaced float64 edges from ``lo`` to ``hi``."""
    return np.linspace(lo, hi, num_bins + 1)


def is_strictly_increasing(edges: np.ndarray) -> bool:
    """True when every edge is finite and larger than the one before."""
    return bool(np.all(np.isfinite(edges)) and np.all(np.diff(edges) > 0))


class _EdgeLookup:
    """Exact, fast bucketing of a group of G variables against fixed interior edges (numpy and torch).

    For variable g, ``index(v) = #{interior edges_g <= v}`` (= ``searchsorted(inner_g, v, "right")``)
    is found with a uniform lookup table of ``K`` cells over ``[lo_g, hi_g]``:
    ``k = int(clip((v - lo_g) * K / (hi_g - lo_g), 0, K - 1))`` is monotone in ``v``, so every edge
    in a cell below ``k`` is ``< v`` and every edge in a cell above is ``> v``; only the (at most
    ``width``, usually 1) edges sharing cell ``k`` are compared. Edges and queries go through the
    same float64 operations, so the result is exact. The G variables share one table, so a whole
    translation or rotation group costs a handful of array operations. Strongly clustered edges
    (``width > max_width``) fall back to binary search (``searchsorted`` / ``torch.bucketize``).
    """

    max_width = 4

    def __init__(self, inners: list[np.ndarray], los: list[float], his: list[float]):
        self.inners = [np.ascontiguousarray(i, dtype=np.float64) for i in inners]
        n_vars = len(self.inners)
        self.lo = np.asarray(los, dtype=np.float64)[:, None]  # (G, 1)
        span = np.asarray(his, dtype=np.float64) - np.asarray(los, dtype=np.float64)
        cells = 1024
        while True:
            self.scale = (cells / span)[:, None]  # (G, 1)
            cell_of_edge = [self._cells(inner[None], g, cells)[0] for g, inner in enumerate(self.inners)]
            counts = [np.bincount(c, minlength=cells) for c in cell_of_edge]
            width = max([int(c.max()) for c in counts] + [1])
            if width <= 1 or cells >= 65536:
                break
            cells *= 2
        self.cells, self.width = cells, width
        base = np.zeros((n_vars, cells), dtype=np.int64)
        cand = np.full((width, n_vars, cells), np.inf)
        for g, (inner, cell, count) in enumerate(zip(self.inners, cell_of_edge, counts)):
            base[g] = np.cumsum(count) - count  # edges in the cells below
            cand[np.arange(len(inner)) - base[g][cell], g, cell] = inner
        self.base = base.reshape(-1)  # (G*K,)
        self.candidates = cand.reshape(width, -1)  # (width, G*K): edges inside each cell, +inf padded
        self.row_offset = (np.arange(n_vars, dtype=np.int64) * cells)[:, None]
        self._torch: dict = {}

    def _cells(self, values: np.ndarray, g: int, cells: int) -> np.ndarray:
        """Cell of ``values (1, m)`` of variable ``g`` (the exact float ops of :meth:`numpy`)."""
        u = (values - self.lo[g : g + 1]) * self.scale[g : g + 1]
        np.clip(u, 0.0, cells - 1.0, out=u)
        return u.astype(np.int64)

    def numpy(self, values: np.ndarray) -> np.ndarray:
        """float64 ``(G, n)`` -> int64 ``(G, n)`` bin indices."""
        if self.width > self.max_width:
            return np.stack([np.searchsorted(e, v, side="right") for e, v in zip(self.inners, values)])
        u = values - self.lo
        u *= self.scale
        np.clip(u, 0.0, self.cells - 1.0, out=u)  # clip before the cast: monotone, overflow-free
        k = u.astype(np.int64)
        k += self.row_offset
        index = np.take(self.base, k)
        for row in self.candidates:
            index += values >= np.take(row, k)
        return index

    def torch(self, values: torch.Tensor) -> torch.Tensor:
        """float64 tensor ``(G, n)`` -> int64 tensor ``(G, n)`` on the same device."""
        key = str(values.device)
        if key not in self._torch:
            as_t = partial(torch.as_tensor, device=values.device)
            self._torch[key] = {
                "lo": as_t(self.lo, dtype=torch.float64),
                "scale": as_t(self.scale, dtype=torch.float64),
                "base": as_t(self.base, dtype=torch.int64),
                "cand": as_t(self.candidates, dtype=torch.float64),
                "offset": as_t(self.row_offset, dtype=torch.int64),
                "inners": [as_t(e, dtype=torch.float64) for e in self.inners],
            }
        t = self._torch[key]
        if self.width > self.max_width:
            return torch.stack([torch.bucketize(v, e, right=True) for e, v in zip(t["inners"], values)])
        u = (values - t["lo"]).mul_(t["scale"]).clamp_(0.0, self.cells - 1.0)
        k = u.to(torch.int64).add_(t["offset"]).reshape(-1)
        index = t["base"].index_select(0, k)
        for row in t["cand"]:
            index += values.reshape(-1) >= row.index_select(0, k)
        return index.reshape(values.shape)


def _is_torch(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def xyz_to_polar(xyz: Any) -> tuple[Any, Any, Any]:
    """``(..., 3)`` translation -> ``(theta, phi, r)`` each ``(...)`` (numpy or torch, same dtype)."""
    if _is_torch(xyz):
        x, y, z = xyz.unbind(-1)
        rho = torch.sqrt(x * x + y * y)
        return torch.atan2(rho, z), torch.atan2(y, x), torch.sqrt(x * x + y * y + z * z)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    rho = np.sqrt(x**2 + y**2)
    return np.arctan2(rho, z), np.arctan2(y, x), np.sqrt(x**2 + y**2 + z**2)


def polar_to_xyz(theta: np.ndarray, phi: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``(theta, phi, r)`` each ``(...)`` (numpy, float64) -> ``(..., 3)`` xyz."""
    sin_theta = np.sin(theta)
    return np.stack([r * sin_theta * np.cos(phi), r * sin_theta * np.sin(phi), r * np.cos(theta)], -1)


def _nonfinite_rows_message(bad_rows: np.ndarray, what: str) -> str:
    """``bad_rows`` bool ``(...)`` over the leading dims -> message with up to 20 row indices."""
    where = np.argwhere(bad_rows)
    listed = [tuple(int(i) for i in row) if len(row) != 1 else int(row[0]) for row in where[:20]]
    more = f" (+{len(where) - 20} more)" if len(where) > 20 else ""
    return f"{what} contain NaN/inf in {len(where)} row(s) at indices {listed}{more}"


def _check_actions(actions_norm: Any, dim: int = 7) -> None:
    """Shape check and NaN/inf check (``ValueError`` naming the rows).

    Fast path: the sum of all values is finite iff every value is finite (barring an overflow of
    the sum, which only falls through to the exact elementwise check).
    """
    if actions_norm.shape[-1:] != (dim,):
        raise ValueError(f"actions_norm must have shape (..., {dim}), got {tuple(actions_norm.shape)}")
    if _is_torch(actions_norm):
        if actions_norm.dtype.is_floating_point and math.isfinite(actions_norm.sum()):
            return
    elif np.issubdtype(actions_norm.dtype, np.floating):
        with np.errstate(all="ignore"):
            if math.isfinite(actions_norm.sum(dtype=np.float64)):
                return
    if _is_torch(actions_norm):
        finite = torch.isfinite(actions_norm)
        if not bool(finite.all()):
            bad = (~finite.all(-1)).cpu().numpy()
            raise ValueError(_nonfinite_rows_message(bad, "actions_norm"))
    else:
        finite = np.isfinite(actions_norm)
        if not finite.all():
            raise ValueError(_nonfinite_rows_message(~finite.all(-1), "actions_norm"))


def _as_float64_actions(actions_norm: Any) -> np.ndarray:
    actions = np.asarray(actions_norm)
    if not (np.issubdtype(actions.dtype, np.floating) or np.issubdtype(actions.dtype, np.integer)):
        raise TypeError(f"actions_norm must be numeric, got dtype {actions.dtype}")
    return actions.astype(np.float64, copy=False)


def _torch_table(
    cache: dict, name: str, table: np.ndarray, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """``table`` as a torch tensor on ``device``/``dtype``, cached under ``(name, device, dtype)``."""
    key = (name, str(device), dtype)
    if key not in cache:
        cache[key] = torch.as_tensor(table, dtype=dtype, device=device)
    return cache[key]


def _polar_into(x: Any, y: Any, z: Any, out: Any) -> Any:
    """Polar conversion of 1-D float64 columns into ``out (3, n)`` = (theta, phi, r) (numpy or torch).

    Same formula and rounding order as :func:`xyz_to_polar` (plain mul/add, no fused ops).
    """
    if _is_torch(x):
        rho_sq = x * x
        rho_sq += y * y
        torch.sqrt(rho_sq + z * z, out=out[2])
        torch.atan2(rho_sq.sqrt_(), z, out=out[0])
        torch.atan2(y, x, out=out[1])
        return out
    rho_sq = x * x
    rho_sq += y * y
    np.sqrt(rho_sq + z * z, out=out[2])
    np.arctan2(np.sqrt(rho_sq, out=rho_sq), z, out=out[0])
    np.arctan2(y, x, out=out[1])
    return out


def _flat_index(indices: list[Any], dims: tuple[int, int, int], offset: int) -> Any:
    """Row-major flat index ``offset + (i0*d1 + i1)*d2 + i2`` of three int64 index arrays (in place)."""
    flat = indices[0]
    flat *= dims[1]
    flat += indices[1]
    flat *= dims[2]
    flat += indices[2]
    if offset:
        flat += offset
    return flat


# ----------------------------------------------------------------------------------------------
# the spatial tokenizer
# ----------------------------------------------------------------------------------------------
class SpatialActionTokenizer:
    """Adaptive action grids: 3 tokens per step (translation cell, rotation cell, gripper).

    Build with :meth:`from_bin_policy` (a checkpoint's edges), :meth:`uniform` or :meth:`from_dict`; the
    constructor takes the edges directly. Fitting grids to data (Gaussian or quantile edges, scipy) is
    training-time work: ``spatialvla.train.grids`` (``gaussian_grids``, ``quantile_grids``, ``fit_gaussians``).

    Args:
        edges: ``{variable: float64 (M+1,) strictly increasing edges}`` for the 3 translation
            variables (theta, phi, r or x, y, z) and roll, pitch, yaw.
        use_spherical: translation grid over (theta, phi, r) (released) or (x, y, z).
        distribution: how the edges were made, recorded as ``action_config["distribution"]``: one of
            :data:`GRID_DISTRIBUTIONS` (the released files say ``"gaussian"``). Not part of equality.
    """

    tokens_per_step = 3
    slot_names = GRID_SLOT_NAMES
    #: the value range [lo, hi] of every grid variable (normalised action space)
    variable_ranges = VARIABLE_RANGES

    def __init__(self, edges: Mapping[str, Any], use_spherical: bool = True, distribution: str = "gaussian"):
        if distribution not in GRID_DISTRIBUTIONS:
            raise ValueError(f"distribution must be one of {list(GRID_DISTRIBUTIONS)}, got {distribution!r}")
        self.distribution = distribution
        self.use_spherical = bool(use_spherical)
        self.translation_names = _translation_names(self.use_spherical)
        self.variable_names = self.translation_names + ROTATION_NAMES
        self.edges: dict[str, np.ndarray] = {}
        for name in self.variable_names:
            if name not in edges:
                raise ValueError(f"missing edges for {name!r}; got {sorted(edges)}")
            e = np.asarray(edges[name], dtype=np.float64).reshape(-1)
            if len(e) < 2 or not is_strictly_increasing(e):
                raise ValueError(f"edges for {name!r} must be >= 2 finite, strictly increasing values")
            self.edges[name] = e
        self.bins = {name: len(self.edges[name]) - 1 for name in self.variable_names}
        self._dims_trans = tuple(self.bins[n] for n in self.translation_names)
        self._dims_rot = tuple(self.bins[n] for n in ROTATION_NAMES)
        self.num_translation = math.prod(self._dims_trans)
        self.num_rotation = math.prod(self._dims_rot)
        self._build_tables()
        self._torch_cache: dict = {}

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_bin_policy(
        cls,
        bin_policy: Mapping[str, Any],
        num_bins: Mapping | None = None,
        use_spherical: bool = True,
        distribution: str = "gaussian",
    ) -> SpatialActionTokenizer:
        """Load the ``processor_config.json`` ``bin_policy`` edge lists (never recomputed).

        If ``num_bins`` is given it must agree with the number of edges.
        """
        names = _translation_names(use_spherical)
        trans, rot = bin_policy["translation"], bin_policy["rotation"]
        edges = {n: trans[f"{n}_bins"] for n in names}
        edges.update({n: rot[f"{n}_bins"] for n in ROTATION_NAMES})
        tok = cls(edges, use_spherical=use_spherical, distribution=distribution)
        if num_bins is not None:
            expected = parse_num_bins(num_bins, use_spherical)
            if expected != tok.bins:
                raise ValueError(f"bin_policy has bins {tok.bins} but num_bins says {expected}")
        return tok

    @classmethod
    def uniform(cls, num_bins: Mapping | None = None, use_spherical: bool = True) -> SpatialActionTokenizer:
        """Uniform edges on every variable's range."""
        bins = parse_num_bins(num_bins, use_spherical)
        edges = {n: uniform_edges(*VARIABLE_RANGES[n], m) for n, m in bins.items()}
        return cls(edges, use_spherical=use_spherical, distribution="uniform")

    # ------------------------------------------------------------------ properties
    @property
    def num_bins(self) -> dict[str, Any]:
        """The ``action_config["num_bins"]`` dict."""
        return {
            "translation": {f"{n}_bins": self.bins[n] for n in self.translation_names},
            "rotation": {f"{n}_bins": self.bins[n] for n in ROTATION_NAMES},
            "gripper": 2,
            "total": self.vocab_size,
        }

    @property
    def bin_policy(self) -> dict[str, dict[str, list[float]]]:
        """The ``processor_config.json`` ``bin_policy`` dict (edge lists, JSON-serialisable)."""
        return {
            "translation": {f"{n}_bins": self.edges[n].tolist() for n in self.translation_names},
            "rotation": {f"{n}_bins": self.edges[n].tolist() for n in ROTATION_NAMES},
        }

    @property
    def vocab_size(self) -> int:
        return self.num_translation + self.num_rotation + 2

    @property
    def slot_ranges(self) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
        """Half-open offset range of each slot: translation, rotation, gripper."""
        nt, nr = self.num_translation, self.num_rotation
        return ((0, nt), (nt, nt + nr), (nt + nr, nt + nr + 2))

    @property
    def action_config(self) -> dict[str, Any]:
        """The processor's ``action_config`` dict for these grids (``processor_config.json``)."""
        return {
            "num_bins": self.num_bins,
            "distribution": self.distribution,
            "use_spherical": self.use_spherical,
        }

    def token_layout(self, action_token_begin_idx: int) -> ActionTokenLayout:
        """The :class:`ActionTokenLayout` of these grids with offset 0 at ``action_token_begin_idx``."""
        return ActionTokenLayout.from_offsets(self.slot_ranges, action_token_begin_idx, self.slot_names)

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "spatial",
            "distribution": self.distribution,
            "use_spherical": self.use_spherical,
            "num_bins": self.num_bins,
            "bin_policy": self.bin_policy,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SpatialActionTokenizer:
        if data.get("type", "spatial") != "spatial":
            raise ValueError(f"not a spatial tokenizer dict: type={data.get('type')!r}")
        return cls.from_bin_policy(
            data["bin_policy"],
            num_bins=data.get("num_bins"),
            use_spherical=data.get("use_spherical", True),
            distribution=data.get("distribution", "gaussian"),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def __repr__(self) -> str:
        trans = ", ".join(f"{n}={self.bins[n]}" for n in self.translation_names)
        rot = ", ".join(f"{n}={self.bins[n]}" for n in ROTATION_NAMES)
        return f"SpatialActionTokenizer({trans} | {rot} | gripper=2; vocab_size={self.vocab_size})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SpatialActionTokenizer):
            return NotImplemented
        return self.use_spherical == other.use_spherical and all(
            np.array_equal(self.edges[n], other.edges[n]) for n in self.variable_names
        )

    __hash__ = None  # mutable numpy content

    # ------------------------------------------------------------------ tables
    def _build_tables(self) -> None:
        """Interior edges for bucketing and the per-cell decode tables (float64)."""
        self._inner = {n: np.ascontiguousarray(self.edges[n][1:-1]) for n in self.variable_names}
        self._lookup_trans, self._lookup_rot = (
            _EdgeLookup(
                [self._inner[n] for n in names],
                [min(self.edges[n][0], VARIABLE_RANGES[n][0]) for n in names],
                [max(self.edges[n][-1], VARIABLE_RANGES[n][1]) for n in names],
            )
            for names in (self.translation_names, ROTATION_NAMES)
        )
        mids = {n: (self.edges[n][1:] + self.edges[n][:-1]) / 2.0 for n in self.variable_names}
        grids = np.meshgrid(*(mids[n] for n in self.translation_names), indexing="ij")
        if self.use_spherical:
            xyz = polar_to_xyz(*grids)
        else:
            xyz = np.stack(grids, -1)
        self._trans_table = np.clip(xyz, -1.0, 1.0).reshape(-1, 3)  # (Nt, 3) xyz per cell
        rot = np.stack(np.meshgrid(*(mids[n] for n in ROTATION_NAMES), indexing="ij"), -1)
        self._rot_table = rot.reshape(-1, 3)  # (Nr, 3)
        # one row per offset: translation xyz, rotation rpy, gripper (g, 0, 0); decoding gathers the
        # 3 rows of a step and keeps the first 7 of their 9 values
        grip_rows = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
        self._decode_table = np.concatenate([self._trans_table, self._rot_table, grip_rows])  # (V, 3)

    def cell_centres(self) -> dict[str, np.ndarray]:
        """Per-token decode values: ``translation (Nt, 3)`` xyz and ``rotation (Nr, 3)`` rpy."""
        return {"translation": self._trans_table.copy(), "rotation": self._rot_table.copy()}

    # ------------------------------------------------------------------ encode
    #: rows per encode chunk: keeps the float64 temporaries cache-resident
    encode_chunk_rows = 1 << 15
    #: torch runs each op multi-threaded, so it prefers larger chunks
    encode_chunk_rows_torch = 1 << 17

    def encode(self, actions_norm: Any) -> Any:
        """``actions_norm (..., 7)`` -> int64 offsets ``(..., 3)`` (numpy in/out or torch in/out).

        Values are clipped to [-1, 1]; NaN/inf raise ``ValueError`` naming the rows. Polar
        conversion and bucketing run in float64 (torch: on the input's device, no host copy),
        in cache-sized chunks of rows. The numpy path is the reference (it reproduces the authors'
        tokens); torch's float64 ``sqrt``/``atan2`` may differ from numpy's by 1 ulp, so the two paths
        can only disagree for a value within ~1e-16 of a bin edge.
        """
        is_torch = _is_torch(actions_norm)
        if is_torch:
            if actions_norm.dtype.is_complex or actions_norm.dtype == torch.bool:
                raise TypeError(f"actions_norm must be a real tensor, got {actions_norm.dtype}")
        else:
            actions_norm = np.asarray(actions_norm)
            if not (
                np.issubdtype(actions_norm.dtype, np.floating)
                or np.issubdtype(actions_norm.dtype, np.integer)
            ):
                raise TypeError(f"actions_norm must be numeric, got dtype {actions_norm.dtype}")
        _check_actions(actions_norm)
        lead_shape = tuple(actions_norm.shape[:-1])
        rows = actions_norm.reshape(-1, 7)
        n = rows.shape[0]
        if is_torch:
            out = torch.empty((n, 3), dtype=torch.int64, device=rows.device)
        else:
            out = np.empty((n, 3), dtype=np.int64)
        step = self.encode_chunk_rows_torch if is_torch else self.encode_chunk_rows
        for start in range(0, n, step):
            stop = min(n, start + step)
            self._encode_rows(rows[start:stop], out[start:stop], is_torch)
        return out.reshape(*lead_shape, 3)

    def _encode_rows(self, rows: Any, out: Any, is_torch: bool) -> None:
        """Encode ``rows (n, 7)`` (any real dtype) into ``out (n, 3)`` int64, in place."""
        if is_torch:
            cols = torch.empty((7, rows.shape[0]), dtype=torch.float64, device=rows.device)
            for j in range(7):  # per-column copies are much faster than a transposing copy in torch
                cols[j].copy_(rows[:, j])
            cols.clamp_(-1.0, 1.0)
        else:
            cols = np.array(rows.T, dtype=np.float64, order="C")
            np.minimum(cols, 1.0, out=cols)
            np.maximum(cols, -1.0, out=cols)
        if self.use_spherical:
            buffer = torch.empty_like(cols[:3]) if is_torch else np.empty_like(cols[:3])
            trans_values = _polar_into(cols[0], cols[1], cols[2], buffer)  # (3, n) theta, phi, r
        else:
            trans_values = cols[:3]
        if is_torch:
            idx_trans, idx_rot = self._lookup_trans.torch(trans_values), self._lookup_rot.torch(cols[3:6])
        else:
            idx_trans, idx_rot = self._lookup_trans.numpy(trans_values), self._lookup_rot.numpy(cols[3:6])
        out[:, 0] = _flat_index(list(idx_trans), self._dims_trans, 0)
        out[:, 1] = _flat_index(list(idx_rot), self._dims_rot, self.num_translation)
        out[:, 2] = cols[GRIPPER_INDEX] >= GRIPPER_OPEN_THRESHOLD
        out[:, 2] += self.num_translation + self.num_rotation

    # ------------------------------------------------------------------ decode
    def decode(self, indices: Any, on_invalid: str = "raise", dtype: Any = None) -> Any:
        """Offsets ``(..., 3)`` -> actions ``(..., 7)`` at bin midpoints (float64 by default).

        ``on_invalid="raise"`` raises ``ValueError`` naming positions whose index lies outside its
        slot's range; ``"clip"`` clamps each index into its slot's range first (authors' behaviour).
        Torch in -> torch out on the same device (``dtype`` default float64; pass e.g.
        ``torch.float32``).
        """
        if not _is_torch(indices):
            indices = np.asarray(indices)
        indices = check_slot_offsets(indices, self.slot_ranges, on_invalid)
        lead_shape = tuple(indices.shape[:-1])
        flat = indices.reshape(-1)
        n = flat.shape[0] // 3
        step = self.encode_chunk_rows
        if _is_torch(indices):
            dtype = dtype or (torch.float64 if indices.device.type != "mps" else torch.float32)
            table = _torch_table(self._torch_cache, "decode", self._decode_table, indices.device, dtype)
            out = torch.empty((n, 7), dtype=dtype, device=indices.device)
            for start in range(0, n, step):  # gather 3 rows (9 values) per step, keep the first 7
                stop = min(n, start + step)
                out[start:stop] = table.index_select(0, flat[3 * start : 3 * stop]).reshape(-1, 9)[:, :7]
            return out.reshape(*lead_shape, 7)
        out = np.empty((n, 7), dtype=np.float64 if dtype is None else dtype)
        for start in range(0, n, step):
            stop = min(n, start + step)
            out[start:stop] = np.take(self._decode_table, flat[3 * start : 3 * stop], axis=0).reshape(-1, 9)[
                :, :7
            ]
        return out.reshape(*lead_shape, 7)

    def adapt_embeddings(self, new_tokenizer: SpatialActionTokenizer, embeddings: Any) -> Any:
        """Re-grid action-token rows ``(V_old, E)`` from these grids to ``new_tokenizer``'s (spatial embedding
        adaptation, docs/DESIGN.md section 5); see ``grid_adaptation.adapt_grid_embeddings``."""
        from .grid_adaptation import adapt_grid_embeddings

        return adapt_grid_embeddings(self, new_tokenizer, embeddings)


def clipped_actions(actions_norm: Any) -> np.ndarray:
    """Normalised actions ``(..., 7)`` (numpy or torch) -> float64 numpy clipped to [-1, 1]; NaN/inf raise."""
    if _is_torch(actions_norm):
        actions_norm = actions_norm.detach().cpu().numpy()
    actions = _as_float64_actions(actions_norm)
    _check_actions(actions)
    return np.clip(actions, -1.0, 1.0)


# ----------------------------------------------------------------------------------------------
# the linear baseline
# ----------------------------------------------------------------------------------------------
class LinearActionTokenizer:
    """RT-2 / OpenVLA baseline: every one of the 7 dimensions in ``num_bins`` uniform bins on [-1, 1].

    7 tokens per step, ``slot_ranges`` = 7 x ``(0, num_bins)`` (the processor maps the same offsets of
    each slot to the same token ids). Inputs are clipped to [-1, 1] (the gripper, 0 = close /
    1 = open, is binned like the other dimensions); decoding returns bin midpoints, and the gripper
    midpoint is binarised (``>= 0.5`` -> 1.0 open, else 0.0 close). Bin assignment follows the same
    left-closed convention as :class:`SpatialActionTokenizer`.
    """

    tokens_per_step = 7
    slot_names = LINEAR_SLOT_NAMES

    def __init__(self, num_bins: int = 256):
        if int(num_bins) < 2:
            raise ValueError(f"num_bins must be >= 2, got {num_bins}")
        self._num_bins = int(num_bins)
        self.edges = np.linspace(-1.0, 1.0, self._num_bins + 1)
        self._inner = np.ascontiguousarray(self.edges[1:-1])
        self._centres = (self.edges[1:] + self.edges[:-1]) / 2.0
        self._torch_cache: dict = {}

    @property
    def num_bins(self) -> int:
        return self._num_bins

    @property
    def vocab_size(self) -> int:
        return self._num_bins

    @property
    def bin_policy(self) -> dict[str, Any]:
        return {"linear": {"num_bins": self._num_bins, "low": -1.0, "high": 1.0}}

    @property
    def slot_ranges(self) -> tuple[tuple[int, int], ...]:
        return tuple((0, self._num_bins) for _ in range(7))

    @property
    def action_config(self) -> dict[str, Any]:
        """The processor's ``action_config`` dict for this tokenizer (``processor_config.json``)."""
        return {"num_bins": self._num_bins, "distribution": "linear"}

    def token_layout(self, action_token_begin_idx: int) -> ActionTokenLayout:
        """The :class:`ActionTokenLayout`: 7 slots sharing the ids ``[begin, begin + num_bins)``."""
        return ActionTokenLayout.from_offsets(self.slot_ranges, action_token_begin_idx, self.slot_names)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "linear", "num_bins": self._num_bins}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LinearActionTokenizer:
        if data.get("type", "linear") != "linear":
            raise ValueError(f"not a linear tokenizer dict: type={data.get('type')!r}")
        return cls(num_bins=int(data["num_bins"]))

    def __repr__(self) -> str:
        return f"LinearActionTokenizer(num_bins={self._num_bins}, tokens_per_step=7)"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LinearActionTokenizer):
            return NotImplemented
        return self._num_bins == other._num_bins

    __hash__ = None

    def encode(self, actions_norm: Any) -> Any:
        """``actions_norm (..., 7)`` -> int64 ``(..., 7)`` bin indices in ``[0, num_bins)``."""
        if _is_torch(actions_norm):
            actions = actions_norm.to(torch.float64)
            _check_actions(actions)
            inner = _torch_table(self._torch_cache, "inner", self._inner, actions.device, torch.float64)
            return torch.bucketize(actions.clamp(-1.0, 1.0).contiguous(), inner, right=True)
        actions = _as_float64_actions(actions_norm)
        _check_actions(actions)
        return np.searchsorted(self._inner, np.clip(actions, -1.0, 1.0), side="right").astype(np.int64)

    def decode(self, indices: Any, on_invalid: str = "raise", dtype: Any = None) -> Any:
        """int ``(..., 7)`` -> ``(..., 7)`` bin midpoints (gripper binarised), float64 by default."""
        if not _is_torch(indices):
            indices = np.asarray(indices)
        indices = check_slot_offsets(indices, self.slot_ranges, on_invalid)
        if _is_torch(indices):
            dtype = dtype or torch.float64
            centres = _torch_table(self._torch_cache, "centres", self._centres, indices.device, dtype)
            out = centres[indices]
            grip = (out[..., GRIPPER_INDEX:] >= GRIPPER_OPEN_THRESHOLD).to(dtype)
            return torch.cat([out[..., :GRIPPER_INDEX], grip], -1)
        out = self._centres[indices]
        out[..., GRIPPER_INDEX] = (out[..., GRIPPER_INDEX] >= GRIPPER_OPEN_THRESHOLD).astype(np.float64)
        return out if dtype is None else out.astype(dtype)


def build_action_tokenizer(
    bin_policy: Mapping[str, Any], action_config: Mapping[str, Any] | None = None
) -> SpatialActionTokenizer | LinearActionTokenizer:
    """The tokenizer a processor's saved ``bin_policy`` / ``action_config`` describe (never recomputed).

    ``bin_policy = {"linear": {"num_bins": M, "low": -1, "high": 1}}`` -> :class:`LinearActionTokenizer`;
    the released edge-list dict (``translation`` / ``rotation``) -> :class:`SpatialActionTokenizer`, which
    needs ``action_config["num_bins"]`` (and reads ``use_spherical``, default True).
    """
    action_config = dict(action_config or {})
    if "linear" in bin_policy:
        spec = bin_policy["linear"]
        low, high = float(spec.get("low", -1.0)), float(spec.get("high", 1.0))
        if (low, high) != (-1.0, 1.0):
            raise ValueError(f"bin_policy['linear'] must span [-1, 1]; got low={low}, high={high}")
        return LinearActionTokenizer(num_bins=int(spec["num_bins"]))
    num_bins = action_config.get("num_bins")
    if num_bins is None:
        raise ValueError("action_config['num_bins'] is required together with bin_policy")
    use_spherical = bool(action_config.get("use_spherical", True))
    distribution = action_config.get("distribution", "gaussian")
    return SpatialActionTokenizer.from_bin_policy(
        bin_policy, num_bins=num_bins, use_spherical=use_spherical, distribution=distribution
    )
