"""The README's secondary example (the main job is ``spatialvla-demo``): a tiny random SpatialVLA,
saved Hub-style, loaded back through the Auto classes with ``trust_remote_code=True``, predicting an
action chunk for the shipped example image.

    python -m spatialvla.examples.random_model_demo [--out DIR] [--instruction TEXT] [--image PNG]

No network and no Hub: the tokenizer is built locally, the weights are random (the actions are
therefore meaningless, but every step of the real pipeline runs: processor, SigLIP, ZoeDepth, Ego3D,
Gemma2, constrained decoding of 3 tokens per step, un-normalisation).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

HERE = Path(__file__).resolve().parent
EXAMPLE_IMAGE = HERE / "example_scene.png"

# Gaussians of the normalised (polar) actions and statistics of a WidowX-like robot: embedded so the
# demo needs no data files; values are of the magnitude of the released Bridge statistics.
DEMO_GAUSSIANS = {
    "x": {"mu": 0.0, "sigma": 0.33},
    "y": {"mu": 0.0, "sigma": 0.32},
    "z": {"mu": -0.2, "sigma": 0.37},
    "theta": {"mu": 2.18, "sigma": 0.78},
    "phi": {"mu": 0.14, "sigma": 1.79},
    "r": {"mu": 0.55, "sigma": 0.30},
    "roll": {"mu": 0.0, "sigma": 0.30},
    "pitch": {"mu": 0.0, "sigma": 0.31},
    "yaw": {"mu": 0.0, "sigma": 0.31},
}
DEMO_STATISTICS = {
    "demo_robot": {
        "action": {
            "q01": [-0.03, -0.04, -0.03, -0.13, -0.13, -0.17, 0.0],
            "q99": [0.03, 0.04, 0.04, 0.13, 0.13, 0.17, 1.0],
            "mean": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.58],
            "std": [0.01, 0.013, 0.012, 0.03, 0.03, 0.04, 0.49],
            "min": [-0.4, -0.4, -0.4, -0.4, -0.4, -0.4, 0.0],
            "max": [0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 1.0],
            "mask": [True, True, True, True, True, True, False],
        },
        "num_transitions": 0,
        "num_trajectories": 0,
    }
}
DEMO_CAMERA = {  # pinhole camera of the 320x240 example image
    "demo_robot": {
        "intrinsic": [[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]],
        "height": 240,
        "width": 320,
    }
}
DEMO_NUM_BINS = {
    "translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2},
    "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4},
    "gripper": 2,
}
DEMO_WORDS = "put pick place the a an red blue green cube block plate bowl on in into of to up open close drawer".split()


#: robot-state statistics of the demo robot with a state (hand xyz in metres, gripper opening in [0, 1])
DEMO_STATE_STATISTICS = {
    "q01": [-0.3, 0.4, 0.05, 0.0],
    "q99": [0.3, 0.9, 0.3, 1.0],
    "mean": [0.0, 0.65, 0.15, 0.6],
    "std": [0.15, 0.12, 0.06, 0.4],
    "min": [-0.4, 0.3, 0.0, 0.0],
    "max": [0.4, 1.0, 0.4, 1.0],
}


def build_and_save(
    out: Path,
    seed: int = 0,
    camera_names: tuple[str, ...] | None = None,
    state_dim: int = 0,
    use_extrinsics: bool = False,
) -> Path:
    """Build the tiny random model + processor and save them as a Hub folder; returns the folder.

    ``camera_names`` (several cameras), ``state_dim`` (a robot state; 4 uses :data:`DEMO_STATE_STATISTICS`,
    another size a symmetric [-1, 1] range) and ``use_extrinsics`` (robot-frame Ego3D) make the multi-view
    / proprioception variant; the defaults are the released single-camera layout."""
    from spatialvla import SpatialVLAConfig, SpatialVLAForConditionalGeneration
    from spatialvla.hub import save_hub_folder
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    torch.manual_seed(seed)
    grids = gaussian_grids(DEMO_GAUSSIANS, num_bins=DEMO_NUM_BINS)
    statistics = json.loads(json.dumps(DEMO_STATISTICS))
    if state_dim:
        statistics["demo_robot"]["state"] = (
            DEMO_STATE_STATISTICS if state_dim == 4 else {"q01": [-1.0] * state_dim, "q99": [1.0] * state_dim}
        )
    processor = build_tiny_processor(
        grids,
        statistics,
        words=DEMO_WORDS,
        intrinsic_config=DEMO_CAMERA,
        camera_names=camera_names,
        state_dim=state_dim,
    )
    views = {} if camera_names is None else {"num_views": len(camera_names)}
    robot_frame = {"use_extrinsics": True, "ego3d_center_m": [0.0, 0.6, 0.15], "ego3d_scale_m": 0.5}
    config = SpatialVLAConfig.tiny(
        base_vocab_size=len(processor.tokenizer) - grids.vocab_size,
        action_slot_sizes=tuple(stop - start for start, stop in grids.slot_ranges),
        state_dim=state_dim,
        **views,
        **(robot_frame if use_extrinsics else {}),
    )
    model = SpatialVLAForConditionalGeneration(config).eval()
    return save_hub_folder(model, processor, out, title="SpatialVLA tiny random demo")


def predict(folder: Path, image: Image.Image, instruction: str) -> dict:
    """Load ``folder`` through the Auto classes and predict one action chunk; returns a report dict."""
    from transformers import AutoModel, AutoProcessor

    t0 = time.perf_counter()
    processor = AutoProcessor.from_pretrained(folder, trust_remote_code=True)
    model = AutoModel.from_pretrained(folder, trust_remote_code=True).eval()
    t_load = time.perf_counter() - t0
    inputs = processor(images=[image], text=[instruction], unnorm_key="demo_robot")
    with torch.no_grad():
        model.predict_action(**inputs)  # warm-up
        t0 = time.perf_counter()
        out = model.predict_action(**inputs)
        t_predict = time.perf_counter() - t0
    decoded = processor.decode_actions(out.action_token_ids, unnorm_key="demo_robot")
    return {
        "model_class": type(model).__module__ + "." + type(model).__name__,
        "instruction": instruction,
        "action_token_ids": np.asarray(out.action_token_ids).tolist(),
        "actions": np.round(np.asarray(decoded["actions"])[0], 5).tolist(),
        "load_s": round(t_load, 3),
        "predict_action_s": round(t_predict, 4),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=None, help="Hub folder to write (default: a temp dir)")
    parser.add_argument("--image", type=Path, default=EXAMPLE_IMAGE)
    parser.add_argument("--instruction", default="put the red cube on the plate")
    args = parser.parse_args(argv)
    torch.set_num_threads(min(2, torch.get_num_threads()))
    with tempfile.TemporaryDirectory() as tmp:
        folder = build_and_save(args.out or Path(tmp) / "spatialvla-tiny")
        report = predict(folder, Image.open(args.image).convert("RGB"), args.instruction)
        report["folder"] = str(folder)
        report["files"] = sorted(p.name for p in folder.iterdir())
    print("actions (T=4 steps x [dx, dy, dz, droll, dpitch, dyaw, gripper]):")
    for step in report["actions"]:
        print("  " + "  ".join(f"{v:+.4f}" for v in step))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
