"""Console scripts of spatialvla.

Every ``spatialvla-*`` command of ``pyproject.toml`` is a ``*_command`` function here: it runs the
command's ``main(argv)`` under :mod:`spatialvla.cli_errors` (a user error prints ``<prog>: error: <message>``
and exits with status 2) and imports that command's module only when it runs, so ``--help`` imports no
torch. ``spatialvla-eval --server URL`` runs :func:`spatialvla.serve.sim_client.main` (the chunks from a
policy server); without ``--server`` it runs :func:`spatialvla.sim.evaluate.main`.

``spatialvla-grids``: build adaptive action grids from Gaussian statistics (a ``gs_*.json`` file) or
from normalised actions (an ``.npy`` of shape (N, 7)), write the ``bin_policy.json`` that goes into
``processor_config.json`` and a picture of the grids (the paper's Fig. 3 idea).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .cli_errors import DefaultsHelpFormatter, console_entry, run_main

if TYPE_CHECKING:
    import numpy as np

    from .action_tokenizer import SpatialActionTokenizer

GRIDS_DESCRIPTION = """\
Build SpatialVLA adaptive action grids and write them to DIR:

  DIR/bin_policy.json   {"bin_policy": edge lists (processor_config.json format),
                         "num_bins": action_config["num_bins"], "use_spherical", "min_sigma", "source"}
  DIR/gaussians.json    the fitted Gaussians in the gs_*.json format (only when STATS is an .npy)
  DIR/grids.png         the translation grid (theta/phi/r cell edges and the same lines in xyz space),
                        the rotation grid edges, and the Gaussian densities on every variable

STATS is either a gs_*.json statistics file (keys x,y,z,theta,phi,r,roll,pitch,yaw, each {mu, sigma},
fitted on normalised actions) or an .npy array (N, 7) of normalised actions
(x, y, z, roll, pitch, yaw, gripper in [-1, 1]); from an .npy the Gaussians are fitted first
(or, with --quantile, the edges are put at the empirical quantiles instead).
"""

GRIDS_EPILOG = """\
examples:
  spatialvla-grids assets/reference/gs_bridge.json --out grids_bridge
  spatialvla-grids actions_norm.npy --out grids_mine --min-sigma 0.0
  spatialvla-grids actions_norm.npy --out grids_q --quantile \\
      --num-bins '{"translation": {"theta_bins": 8, "phi_bins": 16, "r_bins": 4},
                   "rotation": {"roll_bins": 8, "pitch_bins": 8, "yaw_bins": 8}, "gripper": 2}'
"""


def _grids_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spatialvla-grids",
        description=GRIDS_DESCRIPTION,
        epilog=GRIDS_EPILOG,
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("stats", metavar="STATS", help="gs_*.json Gaussian statistics or .npy (N, 7) actions")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder (created if missing)")
    parser.add_argument(
        "--num-bins",
        metavar="JSON",
        default=None,
        help="action_config['num_bins'] as JSON text, a path to a JSON file, or a pretrain --preset name "
        "(tiny, metaworld) (default: released 16/32/8 + 16/16/16 + 2 = 8194 tokens)",
    )
    parser.add_argument(
        "--min-sigma",
        metavar="S",
        type=float,
        default=0.0,
        help="floor for every Gaussian sigma (authors: 0.5 pre-training, 0.0 fine-tuning; default 0.0)",
    )
    parser.add_argument(
        "--quantile",
        action="store_true",
        help="with an .npy: edges at the empirical quantiles (equal data mass) instead of a Gaussian fit",
    )
    parser.add_argument(
        "--cartesian",
        action="store_true",
        help="translation grid over x, y, z in [-1, 1] instead of polar theta, phi, r",
    )
    parser.add_argument("--no-plot", action="store_true", help="skip grids.png")
    return parser


def _parse_num_bins_arg(text: str | None) -> dict[str, Any] | None:
    if text is None:
        return None
    from .train.presets import PRESETS

    if text in PRESETS:  # the grid sizes of a --preset (tiny, metaworld)
        return PRESETS[text].num_bins
    path = Path(text)
    if not text.lstrip().startswith("{") and path.exists():
        text = path.read_text()
    data = json.loads(text)
    return data.get("num_bins", data) if isinstance(data, dict) else data


def build_tokenizer_from_stats(
    stats_path: Path,
    num_bins: dict | None,
    min_sigma: float,
    quantile: bool,
    use_spherical: bool,
) -> tuple[SpatialActionTokenizer, dict | None, str]:
    """-> (tokenizer, Gaussians used or None for quantile grids, source description)."""
    import numpy as np

    from .train.grids import fit_gaussians, gaussian_grids, quantile_grids

    if stats_path.suffix == ".npy":
        actions_norm = np.load(stats_path)
        if actions_norm.ndim != 2 or actions_norm.shape[1] != 7:
            raise SystemExit(
                f"{stats_path}: expected normalised actions of shape (N, 7), got {actions_norm.shape}"
            )
        if quantile:
            tok = quantile_grids(actions_norm, num_bins, use_spherical=use_spherical)
            return tok, None, f"quantiles of {stats_path.name} ({len(actions_norm)} actions)"
        gaussians = fit_gaussians(actions_norm)
        source = f"Gaussians fitted on {stats_path.name} ({len(actions_norm)} actions)"
    else:
        if quantile:
            raise SystemExit("--quantile needs an .npy of normalised actions, not a statistics file")
        gaussians = json.loads(stats_path.read_text())
        source = f"Gaussians from {stats_path.name}"
    tok = gaussian_grids(gaussians, num_bins, min_sigma=min_sigma, use_spherical=use_spherical)
    return tok, gaussians, source


def _translation_lines_xyz(tok: SpatialActionTokenizer, samples: int = 60) -> list[np.ndarray]:
    """Cell-edge lines of the polar grid mapped to xyz: ``[(samples, 3) arrays]``."""
    import numpy as np

    e = tok.edges
    lines = []
    phi = np.linspace(-math.pi, math.pi, samples)
    for theta in e["theta"][1:-1]:  # cones of constant theta, drawn as circles on r = 1
        circle = [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.full_like(phi, np.cos(theta))]
        lines.append(np.stack(circle, 1))
    theta = np.linspace(0.0, math.pi, samples)
    for p in e["phi"][:-1]:  # half planes of constant phi, drawn as meridians on r = 1
        lines.append(np.stack([np.sin(theta) * np.cos(p), np.sin(theta) * np.sin(p), np.cos(theta)], 1))
    return [np.clip(line, -1.0, 1.0) for line in lines]


def _density(gaussians: dict | None, name: str, grid: np.ndarray, min_sigma: float) -> np.ndarray | None:
    import numpy as np

    if gaussians is None or name not in gaussians:
        return None
    mu, sigma = float(gaussians[name]["mu"]), max(float(gaussians[name]["sigma"]), min_sigma)
    if sigma <= 0:
        return None
    return np.exp(-0.5 * ((grid - mu) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))


def plot_grids(
    tok: SpatialActionTokenizer, gaussians: dict | None, path: Path, min_sigma: float = 0.0, title: str = ""
) -> None:
    """Write a PNG: per-variable densities with cell edges, the translation grid in xyz, rotation grid."""
    from .extras import require_extra

    require_extra("plot", "spatialvla-grids' grids.png (or pass --no-plot)")
    import matplotlib
    import numpy as np

    from .action_tokenizer import ROTATION_NAMES, VARIABLE_RANGES

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(20, 8))
    layout = fig.add_gridspec(2, 5)
    names = tok.translation_names + ROTATION_NAMES
    for i, name in enumerate(names):
        ax = fig.add_subplot(layout[i // 3, i % 3])
        lo, hi = VARIABLE_RANGES[name]
        grid = np.linspace(lo, hi, 400)
        dens = _density(gaussians, name, grid, min_sigma)
        if dens is not None:
            ax.plot(grid, dens, color="#d95f02", lw=1.5, label="N(mu, sigma)")
            ax.legend(loc="upper right", fontsize=7)
        for edge in tok.edges[name]:
            ax.axvline(edge, color="#1b9e77", lw=0.6, alpha=0.8)
        ax.set_xlim(lo, hi)
        ax.set_title(f"{name}: {tok.bins[name]} bins (green = cell edges)", fontsize=9)
        ax.set_yticks([])
    ax3 = fig.add_subplot(layout[:, 3], projection="3d")
    if tok.use_spherical:
        for line in _translation_lines_xyz(tok):
            ax3.plot(line[:, 0], line[:, 1], line[:, 2], color="#1b9e77", lw=0.5, alpha=0.7)
    centres = tok.cell_centres()["translation"]
    ax3.scatter(centres[:, 0], centres[:, 1], centres[:, 2], s=2, color="#7570b3")
    ax3.set_title("translation grid in xyz\n(theta cones, phi meridians; dots = cell centres)", fontsize=9)
    ax3.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xlabel="x", ylabel="y", zlabel="z")
    axr = fig.add_subplot(layout[:, 4], projection="3d")
    rot = tok.cell_centres()["rotation"]
    axr.scatter(rot[:, 0], rot[:, 1], rot[:, 2], s=2, color="#e7298a")
    axr.set_title("rotation grid: cell centres", fontsize=9)
    axr.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xlabel="roll", ylabel="pitch", zlabel="yaw")
    fig.suptitle(title or repr(tok), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def grids_main(argv: list[str] | None = None) -> int:
    """Entry point of ``spatialvla-grids`` (see ``--help``)."""
    args = _grids_parser().parse_args(argv)
    stats_path = Path(args.stats)
    if not stats_path.exists():
        raise SystemExit(f"STATS file not found: {stats_path}")
    num_bins = _parse_num_bins_arg(args.num_bins)
    tok, gaussians, source = build_tokenizer_from_stats(
        stats_path, num_bins, args.min_sigma, args.quantile, not args.cartesian
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "bin_policy": tok.bin_policy,
        "num_bins": tok.num_bins,
        "use_spherical": tok.use_spherical,
        "min_sigma": args.min_sigma,
        "source": source,
    }
    (out / "bin_policy.json").write_text(json.dumps(record, indent=2))
    written = [out / "bin_policy.json"]
    if gaussians is not None and stats_path.suffix == ".npy":
        (out / "gaussians.json").write_text(json.dumps(gaussians, indent=4))
        written.append(out / "gaussians.json")
    if not args.no_plot:
        plot_grids(tok, gaussians, out / "grids.png", args.min_sigma, f"{tok!r}\n{source}")
        written.append(out / "grids.png")
    print(
        json.dumps(
            {"tokenizer": repr(tok), "vocab_size": tok.vocab_size, "written": [str(p) for p in written]}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(grids_main())


# ------------------------------------------------------------------------------------------ spatialvla-config
CONFIG_DESCRIPTION = """Print the path of an installed launch config (train/configs), usable from any directory:

    accelerate launch --config_file $(spatialvla-config accelerate_cpu_ddp) -m spatialvla.train.pretrain ...

A config that names another packaged file (the DeepSpeed accelerate config names ds_zero1.json) is written
resolved to --out (default: the user cache) and that copy's path is printed."""


def packaged_configs() -> dict[str, Path]:
    """{name without suffix: path} of the launch configs shipped in ``spatialvla.train``'s ``configs/``."""
    from importlib.resources import files

    folder = Path(str(files("spatialvla.train") / "configs"))
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix in (".yaml", ".json")}


def resolve_config(name: str, out_dir: Path | None = None) -> Path:
    """Path of config ``name`` (``accelerate_cpu_ddp`` or ``accelerate_cpu_ddp.yaml``) with references to other
    packaged configs made absolute (a resolved copy in ``out_dir`` when it has any)."""
    configs = packaged_configs()
    stem = Path(name).stem
    if stem not in configs:
        raise SystemExit(f"unknown config {name!r}; available: {sorted(configs)}")
    path = configs[stem]
    text = path.read_text()
    resolved = text
    for other_path in configs.values():
        for ref in (f"train/configs/{other_path.name}", f"configs/{other_path.name}"):
            resolved = resolved.replace(f": {ref}", f": {other_path}")
    if resolved == text:
        return path
    import os

    out_dir = Path(
        out_dir or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "spatialvla" / "configs"
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / path.name
    target.write_text(resolved)
    return target


def _config_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spatialvla-config", description=CONFIG_DESCRIPTION, formatter_class=DefaultsHelpFormatter
    )
    parser.add_argument("name", nargs="?", help="config name (omit to list them)")
    parser.add_argument(
        "--out", default=None, help="folder for resolved copies (default: ~/.cache/spatialvla/configs)"
    )
    return parser


def config_main(argv: list[str] | None = None) -> int:
    """Entry point of ``spatialvla-config``."""
    args = _config_parser().parse_args(argv)
    if args.name is None:
        for stem, path in packaged_configs().items():
            print(f"{stem}\t{path}")
        return 0
    print(resolve_config(args.name, Path(args.out) if args.out else None))
    return 0


# ------------------------------------------------------------------------------------------ console scripts
def grids_command(argv: Sequence[str] | None = None) -> int:
    """``spatialvla-grids`` (see ``--help``) under the error contract."""
    return run_main(grids_main, "spatialvla-grids", argv)


def config_command(argv: Sequence[str] | None = None) -> int:
    """``spatialvla-config`` (see ``--help``) under the error contract."""
    return run_main(config_main, "spatialvla-config", argv)


stats_command = console_entry("spatialvla.train.stats:main", "spatialvla-stats")
dataset_command = console_entry("spatialvla.train.dataset_cli:main", "spatialvla-dataset")
demo_command = console_entry("spatialvla.examples.demo:main", "spatialvla-demo")
collect_command = console_entry("spatialvla.sim.collect:main", "spatialvla-collect")
eval_remote_command = console_entry("spatialvla.serve.sim_client:main", "spatialvla-eval-remote")
serve_command = console_entry("spatialvla.serve.server:main", "spatialvla-serve")
_eval_local = console_entry("spatialvla.sim.evaluate:main", "spatialvla-eval")
_eval_server = console_entry("spatialvla.serve.sim_client:main", "spatialvla-eval")


def uses_server(argv: Sequence[str]) -> bool:
    """Whether ``spatialvla-eval`` arguments name a policy server (``--server URL`` / ``--server=URL``)."""
    return any(a == "--server" or a.startswith("--server=") for a in argv)


def eval_command(argv: Sequence[str] | None = None) -> int:
    """``spatialvla-eval``: the policy in this process (:mod:`spatialvla.sim.evaluate`), or with
    ``--server URL [--api-key KEY]`` its chunks from ``spatialvla-serve``
    (:func:`spatialvla.serve.sim_client.main`; the ``sim`` package itself never imports ``serve``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    return (_eval_server if uses_server(args) else _eval_local)(args)
