"""Action tokenizers for SpatialVLA: adaptive Gaussian action grids and a linear baseline.

This is a ``trust_remote_code`` Hub file: it imports only the standard library, numpy, scipy and
torch, so it can be copied into a checkpoint folder next to the model files.

Conventions (DESIGN.md section 4)
----------------------------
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
* Edges: ``ppf(linspace(cdf(lo), cdf(hi), M+1))`` of N(mu, max(sigma, min_sigma)), clipped to
  [lo, hi] (bit-equal to the authors). A Gaussian with sigma below ``1e-6 * (hi - lo)`` (e.g. a
  zero-variance dimension of a robot with fixed orientation) has no usable shape: that variable
  gets uniform edges and a ``RuntimeWarning``; so does a Gaussian with no usable mass in the range.
* Spatial embedding adaptation (:meth:`SpatialActionTokenizer.adapt_embeddings`): separable
  trilinear interpolation over the old cell centroids (normalised to [0, 1] per axis, range ends as
  replicate-padded extra nodes), in token-layout order, for input embeddings and lm_head rows alike.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch

__all__ = [
    "DEFAULT_NUM_BINS",
    "GRID_DISTRIBUTIONS",
    "GRID_SLOT_NAMES",
    "LINEAR_SLOT_NAMES",
    "VARIABLE_RANGES",
    "ActionTokenLayout",
    "LinearActionTokenizer",
    "SpatialActionTokenizer",
    "build_action_tokenizer",
    "gaussian_edges",
    "polar_to_xyz",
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
CARTESIAN_NAMES = ("x", "y", "z")
ROTATION_NAMES = ("roll", "pitch", "yaw")
GS_KEYS = ("x", "y", "z", "theta", "phi", "r", "roll", "pitch", "yaw")

#: the released resolution (DESIGN.md section 4): 16*32*8 + 16*16*16 + 2 = 8194 tokens
DEFAULT_NUM_BINS: dict[str, Any] = {
    "translation": {"theta_bins": 16, "phi_bins": 32, "r_bins": 8},
    "rotation": {"roll_bins": 16, "pitch_bins": 16, "yaw_bins": 16},
    "gripper": 2,
    "total": 8194,
}

#: how the edges of :class:`SpatialActionTokenizer` grids were made (``action_config["distribution"]``)
GRID_DISTRIBUTIONS = ("gaussian", "uniform", "quantile")

#: slot names of the adaptive grids (3 tokens per step) and of the linear baseline (7 tokens per step)
GRID_SLOT_NAMES = ("translation", "rotation", "gripper")
LINEAR_SLOT_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")

#: a Gaussian whose effective sigma is below this fraction of the range width is degenerate
DEGENERATE_SIGMA_FRACTION = 1e-6


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------
def _translation_names(use_spherical: bool) -> tuple[str, str, str]:
    return SPHERICAL_NAMES if use_spherical else CARTESIAN_NAMES


def _parse_num_bins(num_bins: Mapping | None, use_spherical: bool) -> dict[str, int]:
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


def _uniform_edges(lo: float, hi: float, num_bins: int) -> np.ndarray:
    return np.linspace(lo, hi, num_bins + 1)


def _is_strictly_increasing(edges: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(edges)) and np.all(np.diff(edges) > 0))


def gaussian_edges(mu: float, sigma: float, lo: float, hi: float, num_bins: int) -> np.ndarray:
    """Equal-probability edges of N(mu, sigma) truncated to [lo, hi]; float64 ``(num_bins+1,)``.

    ``edges = ppf(linspace(cdf(lo), cdf(hi), M+1))`` clipped to [lo, hi] (DESIGN.md section 4, bit-equal to
    the authors' scipy evaluation). Where that formula is ill-conditioned (mass in the far upper tail)
    the mathematically identical survival-function form ``isf(linspace(sf(lo), sf(hi), M+1))`` is
    used; if the Gaussian is degenerate (sigma below ``DEGENERATE_SIGMA_FRACTION * (hi - lo)``) or has
    no usable mass in the range, uniform edges are returned with a ``RuntimeWarning``.
    """
    width = hi - lo
    if not (np.isfinite(mu) and np.isfinite(sigma)):
        raise ValueError(f"Gaussian parameters must be finite, got mu={mu}, sigma={sigma}")
    if sigma < DEGENERATE_SIGMA_FRACTION * width:
        warnings.warn(
            f"degenerate Gaussian (mu={mu:.6g}, sigma={sigma:.3g}) on [{lo:.6g}, {hi:.6g}]: "
            "using uniform edges for this variable",
            RuntimeWarning,
            stacklevel=3,
        )
        return _uniform_edges(lo, hi, num_bins)
    try:  # scipy is needed to fit grids, not to load them: remote-code checkpoints must not require it
        from scipy.stats import norm
    except ImportError as err:
        raise ImportError("Gaussian grids need scipy: pip install scipy") from err
    dist = norm(loc=mu, scale=sigma)
    edges = np.clip(dist.ppf(np.linspace(dist.cdf(lo), dist.cdf(hi), num_bins + 1)), lo, hi)
    if _is_strictly_increasing(edges):
        return edges
    edges = np.clip(dist.isf(np.linspace(dist.sf(lo), dist.sf(hi), num_bins + 1)), lo, hi)
    edges[0], edges[-1] = lo, hi
    if _is_strictly_increasing(edges):
        return edges
    warnings.warn(
        f"Gaussian (mu={mu:.6g}, sigma={sigma:.3g}) has no usable mass on [{lo:.6g}, {hi:.6g}] "
        f"for {num_bins} bins: using uniform edges for this variable",
        RuntimeWarning,
        stacklevel=3,
    )
    return _uniform_edges(lo, hi, num_bins)


def _quantile_edges(values: np.ndarray, lo: float, hi: float, num_bins: int, name: str) -> np.ndarray:
    """Edges at the empirical k/M quantiles of ``values (N,)`` with the range ends as outer edges."""
    inner = np.quantile(values, np.arange(1, num_bins) / num_bins) if num_bins > 1 else np.empty(0)
    edges = np.concatenate([[lo], inner, [hi]])
    if not _is_strictly_increasing(edges):
        warnings.warn(
            f"{name}: empirical quantiles are tied (degenerate data); blending 1e-3 of uniform edges "
            "in to keep the edges strictly increasing",
            RuntimeWarning,
            stacklevel=3,
        )
        edges = (1.0 - 1e-3) * edges + 1e-3 * _uniform_edges(lo, hi, num_bins)
        edges[0], edges[-1] = lo, hi
    return edges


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


def _check_index_dtype(indices: Any) -> None:
    if _is_torch(indices):
        if indices.dtype.is_floating_point or indices.dtype.is_complex or indices.dtype == torch.bool:
            raise TypeError(f"indices must be an integer tensor, got {indices.dtype}")
    elif not np.issubdtype(indices.dtype, np.integer):
        raise TypeError(f"indices must be integers, got dtype {indices.dtype}")


def _slot_bounds(slot_ranges: tuple[tuple[int, int], ...], like: Any) -> tuple[Any, Any]:
    lows = [lo for lo, _ in slot_ranges]
    highs = [hi - 1 for _, hi in slot_ranges]
    if _is_torch(like):
        return (
            torch.tensor(lows, dtype=torch.int64, device=like.device),
            torch.tensor(highs, dtype=torch.int64, device=like.device),
        )
    return np.asarray(lows, dtype=np.int64), np.asarray(highs, dtype=np.int64)


def _validate_indices(indices: Any, slot_ranges: tuple[tuple[int, int], ...], on_invalid: str) -> Any:
    """Check ``indices (..., S)`` against the per-slot ranges; returns int64 indices (clipped if asked).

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
    if _is_torch(indices):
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
# spatial embedding adaptation
# ----------------------------------------------------------------------------------------------
def _normalised_centres(edges: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Bin midpoints of ``edges (M+1,)`` mapped to [0, 1] by the variable range; ``(M,)``."""
    return ((edges[1:] + edges[:-1]) / 2.0 - lo) / (hi - lo)


def _interp_matrix(old_centres: np.ndarray, new_centres: np.ndarray) -> np.ndarray:
    """1-D linear interpolation weights ``(M_new, M_old)`` (rows sum to 1).

    Old values sit at ``old_centres`` (increasing, in [0, 1]); the range ends 0 and 1 are extra nodes
    holding a copy of the nearest old value (replicate padding), so a query outside the old centres
    gets the border value. Query points are ``new_centres`` in [0, 1].
    """
    n_old = len(old_centres)
    nodes = np.concatenate([[0.0], old_centres, [1.0]])
    owner = np.concatenate([[0], np.arange(n_old), [n_old - 1]])  # padded node -> old row
    query = np.clip(new_centres, 0.0, 1.0)
    right = np.clip(np.searchsorted(nodes, query, side="right"), 1, len(nodes) - 1)
    left = right - 1
    span = nodes[right] - nodes[left]
    t = np.where(span > 0, (query - nodes[left]) / np.where(span > 0, span, 1.0), 0.0)
    weights = np.zeros((len(new_centres), n_old), dtype=np.float64)
    rows = np.arange(len(new_centres))
    np.add.at(weights, (rows, owner[left]), 1.0 - t)
    np.add.at(weights, (rows, owner[right]), t)
    return weights


def _apply_separable(
    block: torch.Tensor, mats: list[torch.Tensor], dims_old: tuple[int, ...], out: torch.Tensor
) -> torch.Tensor:
    """Apply the 3 axis matrices ``(A', A), (B', B), (C', C)`` to ``block (A*B*C, E)`` laid out as
    (A, B, C) row-major, writing ``(A'*B'*C', E)`` into ``out``. Three (batched) matmuls, no
    permuting copies."""
    a, b, c = dims_old
    e = block.shape[-1]
    grid = mats[0] @ block.reshape(a, b * c * e)  # (A', B*C*E)
    grid = mats[1] @ grid.reshape(-1, b, c * e)  # (A', B', C*E)
    torch.matmul(mats[2], grid.reshape(-1, c, e), out=out.view(-1, mats[2].shape[0], e))  # (A'*B', C', E)
    return out


# ----------------------------------------------------------------------------------------------
# the spatial tokenizer
# ----------------------------------------------------------------------------------------------
class SpatialActionTokenizer:
    """Adaptive action grids: 3 tokens per step (translation cell, rotation cell, gripper).

    Build with :meth:`from_gaussians`, :meth:`from_bin_policy`, :meth:`uniform`,
    :meth:`from_quantiles` or :meth:`from_dict`; the constructor takes the edges directly.

    Args:
        edges: ``{variable: float64 (M+1,) strictly increasing edges}`` for the 3 translation
            variables (theta, phi, r or x, y, z) and roll, pitch, yaw.
        use_spherical: translation grid over (theta, phi, r) (released) or (x, y, z).
        distribution: how the edges were made, recorded as ``action_config["distribution"]``: one of
            :data:`GRID_DISTRIBUTIONS` (the released files say ``"gaussian"``). Not part of equality.
    """

    tokens_per_step = 3
    slot_names = GRID_SLOT_NAMES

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
            if len(e) < 2 or not _is_strictly_increasing(e):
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
    def from_gaussians(
        cls,
        gaussians: Mapping[str, Mapping[str, float]],
        num_bins: Mapping | None = None,
        min_sigma: float = 0.0,
        use_spherical: bool = True,
    ) -> SpatialActionTokenizer:
        """Equal-probability grids from a gs-format dict ``{name: {"mu", "sigma"}}``.

        Effective sigma is ``max(sigma, min_sigma)`` (0.5 in the authors' pre-training, 0 in
        fine-tuning). A degenerate variable (sigma ~ 0) gets uniform edges and a ``RuntimeWarning``.
        """
        bins = _parse_num_bins(num_bins, use_spherical)
        edges = {}
        for name, m in bins.items():
            lo, hi = VARIABLE_RANGES[name]
            g = gaussians[name]
            sigma = max(float(g["sigma"]), float(min_sigma))
            edges[name] = gaussian_edges(float(g["mu"]), sigma, lo, hi, m)
        return cls(edges, use_spherical=use_spherical)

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
            expected = _parse_num_bins(num_bins, use_spherical)
            if expected != tok.bins:
                raise ValueError(f"bin_policy has bins {tok.bins} but num_bins says {expected}")
        return tok

    @classmethod
    def uniform(cls, num_bins: Mapping | None = None, use_spherical: bool = True) -> SpatialActionTokenizer:
        """Uniform edges on every variable's range."""
        bins = _parse_num_bins(num_bins, use_spherical)
        edges = {n: _uniform_edges(*VARIABLE_RANGES[n], m) for n, m in bins.items()}
        return cls(edges, use_spherical=use_spherical, distribution="uniform")

    @classmethod
    def from_quantiles(
        cls, actions_norm: Any, num_bins: Mapping | None = None, use_spherical: bool = True
    ) -> SpatialActionTokenizer:
        """Edges at the empirical quantiles of ``actions_norm (N, 7)`` (equal data mass per bin).

        Data are clipped to [-1, 1] and polar-converted first; outer edges are the range ends.
        """
        bins = _parse_num_bins(num_bins, use_spherical)
        values = cls._grid_variables(_clipped_actions(actions_norm).reshape(-1, 7), use_spherical)
        edges = {n: _quantile_edges(values[n], *VARIABLE_RANGES[n], m, n) for n, m in bins.items()}
        return cls(edges, use_spherical=use_spherical, distribution="quantile")

    @staticmethod
    def fit_gaussians(actions_norm: Any) -> dict[str, dict[str, float]]:
        """Fit N(mu, sigma) (mean, population std) per variable on ``actions_norm (N, 7)``.

        Returns the gs format: keys x, y, z, theta, phi, r, roll, pitch, yaw, each ``{mu, sigma}``.
        Data are clipped to [-1, 1] first. Zero-variance variables keep ``sigma=0.0`` and raise a
        ``RuntimeWarning``; :meth:`from_gaussians` then uses uniform edges for them.
        """
        actions = _clipped_actions(actions_norm).reshape(-1, 7)
        if actions.shape[0] < 1:
            raise ValueError("fit_gaussians needs at least one action")
        values = SpatialActionTokenizer._grid_variables(actions, True)
        values.update({n: actions[:, i] for i, n in enumerate(CARTESIAN_NAMES)})
        out = {}
        degenerate = []
        for name in GS_KEYS:
            v = values[name]
            mu, sigma = float(np.mean(v)), float(np.std(v))
            if sigma < DEGENERATE_SIGMA_FRACTION * (VARIABLE_RANGES[name][1] - VARIABLE_RANGES[name][0]):
                degenerate.append(name)
            out[name] = {"mu": mu, "sigma": sigma}
        if degenerate:
            warnings.warn(
                f"fit_gaussians: zero-variance (degenerate) variables {degenerate}; their grids will "
                "be uniform",
                RuntimeWarning,
                stacklevel=2,
            )
        return out

    @staticmethod
    def _grid_variables(actions: np.ndarray, use_spherical: bool) -> dict[str, np.ndarray]:
        """Clipped float64 ``(..., 7)`` -> ``{variable: (...)}`` for the 6 grid variables."""
        if use_spherical:
            theta, phi, r = xyz_to_polar(actions[..., :3])
            out = {"theta": theta, "phi": phi, "r": r}
        else:
            out = {n: actions[..., i] for i, n in enumerate(CARTESIAN_NAMES)}
        out.update({n: actions[..., 3 + i] for i, n in enumerate(ROTATION_NAMES)})
        return out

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
        out[:, 2] = cols[6] >= 0.5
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
        indices = _validate_indices(indices, self.slot_ranges, on_invalid)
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

    # ------------------------------------------------------------------ adaptation
    def _interp_matrices(self, new: SpatialActionTokenizer, names: tuple[str, ...]) -> list[np.ndarray]:
        mats = []
        for n_old, n_new in zip(names, names):
            lo, hi = VARIABLE_RANGES[n_old]
            mats.append(
                _interp_matrix(
                    _normalised_centres(self.edges[n_old], lo, hi),
                    _normalised_centres(new.edges[n_new], lo, hi),
                )
            )
        return mats

    def adapt_embeddings(self, new_tokenizer: SpatialActionTokenizer, embeddings: Any) -> Any:
        """Re-grid action-token rows ``(V_old, E)`` from this tokenizer's grids to ``new_tokenizer``'s.

        Spatial embedding adaptation (DESIGN.md section 5): for the translation and rotation 3-D grids the
        new row of cell i is the trilinear interpolation, at the new cell's centroid, of the old rows
        placed at the old centroids (coordinates normalised to [0, 1] per axis by the variable range,
        replicate padding with the range ends as extra nodes), in token-layout index order; gripper rows
        are copied. Works for the input embedding table and the lm_head rows alike. Float32 math;
        returns ``(V_new, E)`` in the input's type, dtype and device.
        """
        if not isinstance(new_tokenizer, SpatialActionTokenizer):
            raise TypeError("new_tokenizer must be a SpatialActionTokenizer")
        if new_tokenizer.use_spherical != self.use_spherical:
            raise ValueError("both tokenizers must use the same translation coordinates")
        is_torch = _is_torch(embeddings)
        table = embeddings if is_torch else torch.from_numpy(np.asarray(embeddings))
        if table.ndim != 2 or table.shape[0] != self.vocab_size:
            raise ValueError(
                f"embeddings must be (vocab_size={self.vocab_size}, E), got {tuple(table.shape)}"
            )
        in_dtype = table.dtype
        work = table.detach().to(torch.float32)
        nt, nr = self.num_translation, self.num_rotation
        nt_new, nr_new = new_tokenizer.num_translation, new_tokenizer.num_rotation
        out = torch.empty((new_tokenizer.vocab_size, work.shape[1]), dtype=torch.float32, device=work.device)
        for names, dims, rows, rows_new in (
            (self.translation_names, self._dims_trans, slice(0, nt), slice(0, nt_new)),
            (ROTATION_NAMES, self._dims_rot, slice(nt, nt + nr), slice(nt_new, nt_new + nr_new)),
        ):
            mats = [
                torch.as_tensor(m, dtype=torch.float32, device=work.device)
                for m in self._interp_matrices(new_tokenizer, names)
            ]
            _apply_separable(work[rows], mats, dims, out=out[rows_new])
        out[nt_new + nr_new :] = work[nt + nr :]  # gripper rows copied
        out = out.to(in_dtype)
        return out if is_torch else out.numpy()


def _clipped_actions(actions_norm: Any) -> np.ndarray:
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
        indices = _validate_indices(indices, self.slot_ranges, on_invalid)
        if _is_torch(indices):
            dtype = dtype or torch.float64
            centres = _torch_table(self._torch_cache, "centres", self._centres, indices.device, dtype)
            out = centres[indices]
            grip = (out[..., 6:] >= 0.5).to(dtype)
            return torch.cat([out[..., :6], grip], -1)
        out = self._centres[indices]
        out[..., 6] = (out[..., 6] >= 0.5).astype(np.float64)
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


# ----------------------------------------------------------------------------------------------
# the action-token layout: the one description of which ids each position of a step may emit
# ----------------------------------------------------------------------------------------------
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
        if other is not None and other != self:
            raise ValueError(
                f"action-token layouts disagree: {self_name} has {self.describe()}, {other_name} has "
                f"{other.describe()}" + (f"; {hint}" if hint else "")
            )

    def check_within(self, vocab_size: int, what: str = "the vocabulary") -> None:
        """Raise ``ValueError`` when a slot range exceeds ``[0, vocab_size)``."""
        hi = self.id_span[1]
        if hi > int(vocab_size):
            raise ValueError(f"action-token layout {self.describe()} exceeds {what} of {int(vocab_size)} ids")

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
