"""Spatial embedding adaptation: re-grid action-token rows to new adaptive grids (docs/DESIGN.md section 5).

A ``trust_remote_code`` Hub file (imports numpy, torch and, relatively, ``conventions``); it works on two
``SpatialActionTokenizer`` objects (their ``edges``, ``bins``, ``variable_ranges``, ...), which call it from
``SpatialActionTokenizer.adapt_embeddings`` (also the model's post-training adaptation).

For each of the translation and rotation grids (3-D tensor-product grids), the new row of cell i is the
trilinear interpolation, at the new cell's centroid, of the old rows placed at the old cells' centroids:
coordinates normalised to [0, 1] per axis by the variable's range, replicate padding with the range ends as
extra nodes, in token-layout index order ((theta, phi, r) or (x, y, z), then (roll, pitch, yaw)). The grids
are tensor products, so the interpolation is separable: one 1-D weight matrix per axis, three matmuls,
exact for a field linear in the coordinates. Gripper rows are copied. Float32 math.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .conventions import ROTATION_NAMES

__all__ = ["adapt_grid_embeddings", "axis_interpolation_matrix"]


def _normalised_centres(edges: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Bin midpoints of ``edges (M+1,)`` mapped to [0, 1] by the variable range; ``(M,)``."""
    return ((edges[1:] + edges[:-1]) / 2.0 - lo) / (hi - lo)


def axis_interpolation_matrix(old_centres: np.ndarray, new_centres: np.ndarray) -> np.ndarray:
    """1-D linear interpolation weights ``(M_new, M_old)`` float64 (rows sum to 1).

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


def _axis_matrices(old, new, names: tuple[str, ...], device) -> list[torch.Tensor]:
    """float32 ``(M_new, M_old)`` matrices of the three axes ``names`` on ``device``."""
    mats = []
    for name in names:
        lo, hi = old.variable_ranges[name]
        weights = axis_interpolation_matrix(
            _normalised_centres(old.edges[name], lo, hi), _normalised_centres(new.edges[name], lo, hi)
        )
        mats.append(torch.as_tensor(weights, dtype=torch.float32, device=device))
    return mats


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


def adapt_grid_embeddings(old_tokenizer, new_tokenizer, embeddings: Any) -> Any:
    """Re-grid action-token rows ``(V_old, E)`` from ``old_tokenizer``'s grids to ``new_tokenizer``'s.

    Both are ``SpatialActionTokenizer`` with the same translation coordinates. Works for the input
    embedding table and the lm_head rows alike. Float32 math; returns ``(V_new, E)`` in the input's type
    (numpy or torch), dtype and device.
    """
    if not isinstance(new_tokenizer, type(old_tokenizer)):
        raise TypeError("new_tokenizer must be a SpatialActionTokenizer")
    if new_tokenizer.use_spherical != old_tokenizer.use_spherical:
        raise ValueError("both tokenizers must use the same translation coordinates")
    is_torch = isinstance(embeddings, torch.Tensor)
    table = embeddings if is_torch else torch.from_numpy(np.asarray(embeddings))
    if table.ndim != 2 or table.shape[0] != old_tokenizer.vocab_size:
        raise ValueError(
            f"embeddings must be (vocab_size={old_tokenizer.vocab_size}, E), got {tuple(table.shape)}"
        )
    in_dtype = table.dtype
    work = table.detach().to(torch.float32)
    nt, nr = old_tokenizer.num_translation, old_tokenizer.num_rotation
    nt_new, nr_new = new_tokenizer.num_translation, new_tokenizer.num_rotation
    out = torch.empty((new_tokenizer.vocab_size, work.shape[1]), dtype=torch.float32, device=work.device)
    trans = old_tokenizer.translation_names
    for names, rows, rows_new in (
        (trans, slice(0, nt), slice(0, nt_new)),
        (ROTATION_NAMES, slice(nt, nt + nr), slice(nt_new, nt_new + nr_new)),
    ):
        dims = tuple(old_tokenizer.bins[n] for n in names)
        mats = _axis_matrices(old_tokenizer, new_tokenizer, names, work.device)
        _apply_separable(work[rows], mats, dims, out=out[rows_new])
    out[nt_new + nr_new :] = work[nt + nr :]  # gripper rows copied
    out = out.to(in_dtype)
    return out if is_torch else out.numpy()
