"""Dataset statistics (released format, DESIGN.md section 7), action normalisation and grid Gaussians (DESIGN.md section 4).

CLI::

    spatialvla-stats DATASET --out DIR [--key NAME] [--action-key action] [--proprio-key KEY]
                     [--state-key KEY] [--no-plot]

writes ``DIR/statistics.json`` ({key: statistics}; with ``--state-key`` (also spelt ``--state_key``) a
``"state"`` entry, the statistics of the robot-state input), ``DIR/gaussians.json`` (x,y,z,theta,phi,r,roll,pitch,
yaw -> {mu, sigma}, fitted on the normalised actions by ``spatialvla.train.grids.fit_gaussians``) and
``DIR/action_distributions.png`` (histograms of the normalised actions with the fitted Gaussians; without
matplotlib, the ``[plot]`` extra, the picture is skipped with a one-line note and the command still
succeeds; ``--no-plot`` skips it always).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..conventions import ACTION_DIM_NAMES, default_action_mask
from ..lerobot_io import LeRobotDataset, array_stats


def __getattr__(name: str):
    """``normalize_actions``: the one implementation (``spatialvla.normalization``, the processor uses it
    too), imported on first use because it imports torch (``spatialvla-stats --help`` stays fast)."""
    if name == "normalize_actions":
        from ..normalization import normalize_actions

        return normalize_actions
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99")
_NUMERIC = ("float32", "float64", "int64", "int32", "int16", "uint8", "uint16", "bool")


def array_statistics(values: np.ndarray) -> dict[str, list[float]]:
    """Released-format {mean, std, min, max, q01, q99} over axis 0 of (N, D) ``values`` (float64, lists)."""
    stats = array_stats(np.asarray(values).reshape(len(values), -1))
    return {k: stats[k].tolist() for k in ("mean", "std", "min", "max", "q01", "q99")}


def compute_statistics(
    dataset: LeRobotDataset | Any | str | os.PathLike,
    action_key: str = "action",
    proprio_key: str | None = "observation.state",
    mask: Sequence[bool] | None = None,
    state_key: str | None = None,
) -> dict[str, Any]:
    """Released-format statistics of one LeRobot dataset.

    Args:
        state_key: the (D,) robot-state feature the model takes as input (None: no ``"state"`` entry); it
            must exist (a KeyError lists the features), be 1-D and finite.

    Returns:
        {"action": {mean,std,min,max,q01,q99: [7], "mask": [7 bools]}, "proprio": {...} (only when
        ``proprio_key`` exists), "state": {mean,std,min,max,q01,q99: [D]} (only with ``state_key``; the
        processor normalises the state input with its q01 / q99), "num_transitions": frames,
        "num_trajectories": episodes}.
    """
    ds = getattr(dataset, "ds", dataset)  # a SpatialVLAFrameDataset holds its LeRobotDataset as .ds
    ds = ds if isinstance(ds, LeRobotDataset) else LeRobotDataset(ds)
    if ds.num_frames == 0:
        raise ValueError(f"the dataset {ds.root} has no frames: no statistics can be computed")
    ds._check_key(action_key, kinds=_NUMERIC, what="action feature")
    actions = ds.column(action_key).reshape(ds.num_frames, -1)
    ds.check_finite(action_key, actions)  # NaN / inf: named by file, episode, frame and dimension
    mask = default_action_mask(actions.shape[1]) if mask is None else [bool(m) for m in mask]
    if len(mask) != actions.shape[1]:
        raise ValueError(f"mask has {len(mask)} entries for {actions.shape[1]} action dims")
    out: dict[str, Any] = {"action": array_statistics(actions) | {"mask": mask}}
    if proprio_key is not None and proprio_key in ds.features:
        proprio = ds.column(proprio_key).reshape(ds.num_frames, -1)
        ds.check_finite(proprio_key, proprio)
        out["proprio"] = array_statistics(proprio)
    if state_key is not None:
        out["state"] = array_statistics(state_column(ds, state_key))
    out["num_transitions"] = int(ds.num_frames)
    out["num_trajectories"] = int(ds.num_episodes)
    return out


def state_column(ds: LeRobotDataset, state_key: str) -> np.ndarray:
    """(N, D) values of the 1-D robot-state feature ``state_key``; errors name the feature and the choices."""
    ds._check_key(state_key, kinds=_NUMERIC, what="state feature")
    shape = list(ds.features[state_key]["shape"])
    if len(shape) != 1:
        vectors = [k for k, f in ds.features.items() if f["dtype"] in _NUMERIC and len(f["shape"]) == 1]
        raise ValueError(
            f"state feature {state_key!r} has shape {shape}, expected a 1-D [D] robot state; 1-D features: {vectors}"
        )
    state = ds.column(state_key).reshape(ds.num_frames, -1)
    ds.check_finite(state_key, state)
    return state


def fit_grid_gaussians(actions_raw: np.ndarray, stats: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """Normalise raw actions (N, 7) with ``stats`` (released format or its "action" entry) and fit the
    grid Gaussians with :func:`~spatialvla.train.grids.fit_gaussians` (polar conversion happens there)."""
    from ..normalization import normalize_actions
    from .grids import fit_gaussians  # imports torch (the action tokenizer): only when fitting

    action_stats = stats["action"] if "action" in stats else stats
    actions_raw = np.asarray(actions_raw)
    if actions_raw.shape[-1] != 7:
        raise ValueError(f"grid Gaussians need 7-D actions (xyz, rpy, gripper), got {actions_raw.shape}")
    actions_norm = normalize_actions(actions_raw.reshape(-1, 7), action_stats)
    gs = fit_gaussians(actions_norm)
    return {k: {"mu": float(v["mu"]), "sigma": float(v["sigma"])} for k, v in gs.items()}


def plot_action_distributions(
    actions_norm: np.ndarray,
    gaussians: Mapping[str, Mapping[str, float]],
    path: str | os.PathLike,
    title: str = "",
) -> None:
    """Histograms of normalised actions (x..gripper) and polar theta/phi/r with fitted N(mu, sigma)."""
    from ..extras import require_extra

    require_extra("plot", "spatialvla-stats' action_distributions.png")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..action_tokenizer import xyz_to_polar

    polar = np.stack([np.asarray(v) for v in xyz_to_polar(actions_norm[:, :3].astype(np.float64))], 1)
    panels = [(n, actions_norm[:, i]) for i, n in enumerate(ACTION_DIM_NAMES)]
    panels += [(n, polar[:, i]) for i, n in enumerate(("theta", "phi", "r"))]
    fig, axes = plt.subplots(2, 5, figsize=(18, 6.5))
    for ax, (name, v) in zip(axes.ravel(), panels):
        ax.hist(v, bins=60, density=True, color="#7aa6c2", alpha=0.85)
        g = gaussians.get(name)
        if g is not None and g["sigma"] > 0:
            lo, hi = float(v.min()), float(v.max())
            pad = 0.1 * (hi - lo + 1e-6)
            xs = np.linspace(lo - pad, hi + pad, 300)
            pdf = np.exp(-0.5 * ((xs - g["mu"]) / g["sigma"]) ** 2) / (g["sigma"] * np.sqrt(2 * np.pi))
            ax.plot(xs, pdf, "r-", lw=1.5, label=f"N({g['mu']:.2f}, {g['sigma']:.2f})")
            ax.legend(fontsize=8)
        ax.set_title(name)
    fig.suptitle(f"normalised action distributions {title}".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    """The options of ``spatialvla-stats``."""
    from ..cli_errors import DefaultsHelpFormatter

    p = argparse.ArgumentParser(
        prog="spatialvla-stats", description=__doc__.splitlines()[0], formatter_class=DefaultsHelpFormatter
    )
    p.add_argument("dataset", help="LeRobot v3.0 dataset root")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--key", default=None, help="dataset key in statistics.json (default: the folder name)")
    p.add_argument("--action-key", default="action", help="the 7-D action feature")
    p.add_argument(
        "--proprio-key", default="observation.state", help="proprioception feature (skipped when absent)"
    )
    p.add_argument(
        "--state-key",
        "--state_key",
        dest="state_key",
        default=None,
        help="robot-state feature the model takes as input: adds its 'state' statistics (q01/q99 normalise it)",
    )
    p.add_argument(
        "--no-plot",
        action="store_true",
        help="skip action_distributions.png (skipped with a note anyway when matplotlib is missing)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``spatialvla-stats DATASET --out DIR [--key NAME] [--no-plot]``."""
    from ..extras import missing_modules

    p = build_parser()
    args = p.parse_args(argv)

    from tqdm.auto import tqdm

    try:  # bad input: a one-line error and exit status 2, before anything is written
        ds = LeRobotDataset(args.dataset)
        stats = compute_statistics(
            ds, action_key=args.action_key, proprio_key=args.proprio_key, state_key=args.state_key
        )
        dim = len(stats["action"]["q01"])
        if dim != 7:
            raise ValueError(
                f"feature {args.action_key!r} has {dim} dimensions; SpatialVLA's grids need 7 "
                "(x, y, z, roll, pitch, yaw, gripper)"
            )
    except (FileNotFoundError, KeyError, ValueError, TypeError) as err:
        p.error(str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err))
    missing_plot = [] if args.no_plot else missing_modules("plot")
    steps = tqdm(total=4, desc="spatialvla-stats", disable=None)
    key = args.key or Path(args.dataset).resolve().name
    steps.update()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "statistics.json").write_text(json.dumps({key: stats}, indent=2))
    actions = ds.column(args.action_key).reshape(ds.num_frames, -1)
    gs = fit_grid_gaussians(actions, stats)
    steps.update()
    (out / "gaussians.json").write_text(json.dumps(gs, indent=4))
    steps.update()
    plot = None
    if not (args.no_plot or missing_plot):
        from ..normalization import normalize_actions  # torch: only when plotting (--help stays fast)

        plot = out / "action_distributions.png"
        plot_action_distributions(normalize_actions(actions, stats["action"]), gs, plot, key)
    steps.update()
    steps.close()
    if missing_plot:
        print(
            f"spatialvla-stats: note: action_distributions.png skipped: {', '.join(missing_plot)} is not "
            "installed (pip install 'spatialvla[plot]'; --no-plot silences this)",
            file=sys.stderr,
        )
    summary = {"key": key, "out": str(out), "num_transitions": stats["num_transitions"]}
    print(json.dumps(summary | {"plot": None if plot is None else str(plot)}))
    return 0


if __name__ == "__main__":  # pragma: no cover
    from ..cli_errors import run_main

    raise SystemExit(run_main(main, "spatialvla-stats"))
