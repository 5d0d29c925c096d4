"""Fitting adaptive action grids (training time, scipy): Gaussians, equal-probability and quantile edges.

docs/DESIGN.md section 4: for a grid variable with range ``[lo, hi]``, a fitted Gaussian ``N(mu, sigma)``
(``sigma`` floored at ``min_sigma``: 0.5 in the authors' pre-training, 0 in fine-tuning) and ``M`` bins,
the ``M + 1`` edges are ``ppf(linspace(cdf(lo), cdf(hi), M + 1))`` clipped to ``[lo, hi]``. A trained
model's edges travel in its checkpoint (``bin_policy``) and are loaded from there, never recomputed: this
module is what builds them in the first place (``spatialvla-grids``, ``spatialvla-stats``, pre-training,
spatial embedding adaptation), so the inference files need no scipy.

Variables: the normalised actions ``(N, 7)`` are clipped to [-1, 1]; translation is fitted both as
``x, y, z`` and in polar form ``theta, phi, r`` (the gs format: keys x, y, z, theta, phi, r, roll, pitch,
yaw, each ``{mu, sigma}``).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..action_tokenizer import (
    CARTESIAN_NAMES,
    VARIABLE_RANGES,
    SpatialActionTokenizer,
    clipped_actions,
    is_strictly_increasing,
    parse_num_bins,
    uniform_edges,
    xyz_to_polar,
)
from ..conventions import ACTION_DIM, ROTATION_NAMES

__all__ = [
    "DEGENERATE_SIGMA_FRACTION",
    "GS_KEYS",
    "fit_gaussians",
    "gaussian_edges",
    "gaussian_grids",
    "grid_variables",
    "quantile_edges",
    "quantile_grids",
]

#: the keys of a gs-format statistics dict (the authors' ``gs_*.json`` files)
GS_KEYS = ("x", "y", "z", "theta", "phi", "r", "roll", "pitch", "yaw")
#: a Gaussian whose effective sigma is below this fraction of the range width is degenerate
DEGENERATE_SIGMA_FRACTION = 1e-6


# ----------------------------------------------------------------------------------------------- edges
def gaussian_edges(mu: float, sigma: float, lo: float, hi: float, num_bins: int) -> np.ndarray:
    """Equal-probability edges of N(mu, sigma) truncated to [lo, hi]; float64 ``(num_bins+1,)``.

    ``edges = ppf(linspace(cdf(lo), cdf(hi), M+1))`` clipped to [lo, hi] (docs/DESIGN.md section 4,
    bit-equal to the authors' scipy evaluation). Where that formula is ill-conditioned (mass in the far
    upper tail) the mathematically identical survival-function form ``isf(linspace(sf(lo), sf(hi), M+1))``
    is used; if the Gaussian is degenerate (sigma below ``DEGENERATE_SIGMA_FRACTION * (hi - lo)``) or has
    no usable mass in the range, uniform edges are returned with a ``RuntimeWarning``.
    """
    from scipy.stats import norm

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
        return uniform_edges(lo, hi, num_bins)
    dist = norm(loc=mu, scale=sigma)
    edges = np.clip(dist.ppf(np.linspace(dist.cdf(lo), dist.cdf(hi), num_bins + 1)), lo, hi)
    if is_strictly_increasing(edges):
        return edges
    edges = np.clip(dist.isf(np.linspace(dist.sf(lo), dist.sf(hi), num_bins + 1)), lo, hi)
    edges[0], edges[-1] = lo, hi
    if is_strictly_increasing(edges):
        return edges
    warnings.warn(
        f"Gaussian (mu={mu:.6g}, sigma={sigma:.3g}) has no usable mass on [{lo:.6g}, {hi:.6g}] "
        f"for {num_bins} bins: using uniform edges for this variable",
        RuntimeWarning,
        stacklevel=3,
    )
    return uniform_edges(lo, hi, num_bins)


def quantile_edges(values: np.ndarray, lo: float, hi: float, num_bins: int, name: str) -> np.ndarray:
    """Edges at the empirical k/M quantiles of ``values (N,)`` with the range ends as outer edges."""
    inner = np.quantile(values, np.arange(1, num_bins) / num_bins) if num_bins > 1 else np.empty(0)
    edges = np.concatenate([[lo], inner, [hi]])
    if not is_strictly_increasing(edges):
        warnings.warn(
            f"{name}: empirical quantiles are tied (degenerate data); blending 1e-3 of uniform edges "
            "in to keep the edges strictly increasing",
            RuntimeWarning,
            stacklevel=3,
        )
        edges = (1.0 - 1e-3) * edges + 1e-3 * uniform_edges(lo, hi, num_bins)
        edges[0], edges[-1] = lo, hi
    return edges


def grid_variables(actions: np.ndarray, use_spherical: bool) -> dict[str, np.ndarray]:
    """Clipped float64 ``(..., 7)`` normalised actions -> ``{variable: (...)}`` for the 6 grid variables."""
    if use_spherical:
        theta, phi, r = xyz_to_polar(actions[..., :3])
        out = {"theta": theta, "phi": phi, "r": r}
    else:
        out = {n: actions[..., i] for i, n in enumerate(CARTESIAN_NAMES)}
    out.update({n: actions[..., 3 + i] for i, n in enumerate(ROTATION_NAMES)})
    return out


# ----------------------------------------------------------------------------------------------- grids
def gaussian_grids(
    gaussians: Mapping[str, Mapping[str, float]],
    num_bins: Mapping | None = None,
    min_sigma: float = 0.0,
    use_spherical: bool = True,
) -> SpatialActionTokenizer:
    """Equal-probability grids from a gs-format dict ``{name: {"mu", "sigma"}}``.

    Effective sigma is ``max(sigma, min_sigma)`` (0.5 in the authors' pre-training, 0 in fine-tuning).
    A degenerate variable (sigma ~ 0) gets uniform edges and a ``RuntimeWarning``. ``num_bins`` is the
    ``action_config["num_bins"]`` dict (None: the released 16/32/8 + 16/16/16 + 2).
    """
    bins = parse_num_bins(num_bins, use_spherical)
    edges = {}
    for name, m in bins.items():
        lo, hi = VARIABLE_RANGES[name]
        g = gaussians[name]
        sigma = max(float(g["sigma"]), float(min_sigma))
        edges[name] = gaussian_edges(float(g["mu"]), sigma, lo, hi, m)
    return SpatialActionTokenizer(edges, use_spherical=use_spherical)


def quantile_grids(
    actions_norm: Any, num_bins: Mapping | None = None, use_spherical: bool = True
) -> SpatialActionTokenizer:
    """Edges at the empirical quantiles of ``actions_norm (N, 7)`` (equal data mass per bin).

    Data are clipped to [-1, 1] and polar-converted first; outer edges are the range ends.
    """
    bins = parse_num_bins(num_bins, use_spherical)
    values = grid_variables(clipped_actions(actions_norm).reshape(-1, ACTION_DIM), use_spherical)
    edges = {n: quantile_edges(values[n], *VARIABLE_RANGES[n], m, n) for n, m in bins.items()}
    return SpatialActionTokenizer(edges, use_spherical=use_spherical, distribution="quantile")


def fit_gaussians(actions_norm: Any) -> dict[str, dict[str, float]]:
    """Fit N(mu, sigma) (mean, population std) per variable on ``actions_norm (N, 7)``.

    Returns the gs format: keys x, y, z, theta, phi, r, roll, pitch, yaw, each ``{mu, sigma}``. Data are
    clipped to [-1, 1] first. Zero-variance variables keep ``sigma=0.0`` and raise a ``RuntimeWarning``;
    :func:`gaussian_grids` then uses uniform edges for them.
    """
    actions = clipped_actions(actions_norm).reshape(-1, ACTION_DIM)
    if actions.shape[0] < 1:
        raise ValueError("fit_gaussians needs at least one action")
    values = grid_variables(actions, True)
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
            f"fit_gaussians: zero-variance (degenerate) variables {degenerate}; their grids will be uniform",
            RuntimeWarning,
            stacklevel=2,
        )
    return out
