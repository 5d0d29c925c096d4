"""Collected MetaWorld data through the training scripts, and the trained model through the harness."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("metaworld", reason="the [sim] extra is not installed")

from spatialvla.sim.collect import collect, rollout_expert  # noqa: E402
from spatialvla.sim.metaworld_env import CameraSpec, MetaWorldEnv  # noqa: E402

TASKS = ["reach", "button-press-topdown"]


@pytest.fixture(scope="module")
def mw_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("mw") / "ds"
    summary = collect(TASKS, episodes=2, out=out, seed=3, image_size=64, max_steps=150, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def mw_checkpoint(mw_dataset, tmp_path_factory):
    from spatialvla.train import pretrain

    root, _ = mw_dataset
    out = tmp_path_factory.mktemp("run") / "tiny"
    argv = [
        "--tiny",
        "--dataset",
        f"mw={root}",
        "--depth_key",
        "observation.depth",
        "--intrinsic_feature",
        "observation.intrinsic",
        "--output_dir",
        str(out),
        "--max_steps",
        "4",
        "--per_device_train_batch_size",
        "4",
        "--learning_rate",
        "1e-3",
        "--use_cpu",
        "--report_to",
        "none",
        "--save_strategy",
        "no",
        "--logging_steps",
        "1",
        "--seed",
        "0",
        "--ego3d_patch_reso",
        "7",  # the tiny preset's patch 14 in 2-px depth blocks: the override end to end through the harness
    ]
    assert pretrain.main(argv) == 0
    (out / "metaworld.json").write_text(
        json.dumps({"camera": {"name": "corner4", "image_size": 64, "crop": None}})
    )
    return out


def test_collected_dataset_layout(mw_dataset):
    from spatialvla.lerobot_io import LeRobotDataset

    root, summary = mw_dataset
    ds = LeRobotDataset(root)
    feats = ds.features
    assert feats["observation.images.image"]["dtype"] == "video"
    # LeRobot's layout: depth as a native depth video, K flat row-major (read back as (3, 3))
    assert feats["observation.depth"]["dtype"] == "video" and feats["observation.depth"]["shape"] == [
        64,
        64,
        1,
    ]
    assert ds.depth_keys == ["observation.depth"] and ds.column("observation.intrinsic").shape[1:] == (3, 3)
    assert feats["observation.intrinsic"]["shape"] == [9] and feats["action"]["shape"] == [7]
    assert feats["observation.state"]["shape"] == [4]
    assert feats["observation.state"]["names"] == ["hand_x", "hand_y", "hand_z", "gripper_opening"]
    assert ds.num_episodes == 4 and sorted(set(ds.tasks)) == sorted(
        ["Reach a goal position", "Press a button from the top"]
    )
    assert summary["frames"] == len(ds) and all(t["dropped"] == 0 for t in summary["tasks"].values())
    frame = ds.get_frame(0)
    assert frame["observation.depth"].dtype == np.float32 and (frame["observation.depth"] == 0).any()
    # state starts with the hand position, actions are metres per step within +-1 cm
    actions = ds.column("action")
    assert np.abs(actions[:, :3]).max() <= 0.01 + 1e-7 and np.all(actions[:, 3:6] == 0)
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert {"action", "observation.state", "observation.intrinsic"} <= set(stats)


def test_chunks_are_the_experts_true_future_actions(mw_dataset):
    from spatialvla.train.data import SpatialVLAFrameDataset

    root, _ = mw_dataset
    frames = SpatialVLAFrameDataset(
        root, depth_key="observation.depth", intrinsic_feature="observation.intrinsic", horizon=4
    )
    # replay the first reach demo: MuJoCo is deterministic, so the expert's actions are reproduced exactly
    env = MetaWorldEnv(
        "reach", seed=3, split="train", camera=CameraSpec("corner4", 64), max_episode_steps=150
    )
    try:
        replay, ok = rollout_expert(env, 0, 150)
    finally:
        env.close()
    assert ok
    start, stop = frames.ds.episode_bounds(0)
    assert stop - start == len(replay["action"])
    np.testing.assert_array_equal(frames.actions[start:stop], replay["action"])
    stored_mm = np.stack([frames.ds.depth_m("observation.depth", i) for i in range(start, stop)]) * 1000.0
    np.testing.assert_array_equal(stored_mm == 0, replay["observation.depth"] == 0)
    assert np.abs(stored_mm - replay["observation.depth"]).max() <= 1.4  # half a 12-bit log code up to 5 m
    for t in (0, 5, stop - start - 2):
        sample = frames[start + t]
        valid = sample["action_mask"]
        n = int(valid.sum())
        assert n == min(4, stop - start - t)
        np.testing.assert_array_equal(sample["actions"][:n], replay["action"][t : t + n])
        np.testing.assert_allclose(
            sample["depth_m"], replay["observation.depth"][t] * np.float32(1e-3), atol=1.4e-3
        )
        np.testing.assert_array_equal(sample["intrinsic"], replay["observation.intrinsic"][t])


def test_collected_dataset_trains_and_batched_eval_equals_one_at_a_time(mw_checkpoint, tmp_path):
    from spatialvla.sim.evaluate import build_parser, evaluate

    assert json.loads((mw_checkpoint / "config.json").read_text())["ego3d_patch_reso"] == 7

    def run(num_envs: int, execution: str) -> dict:
        args = build_parser().parse_args(
            [
                "--policy",
                str(mw_checkpoint),
                "--tasks",
                "reach",
                "--episodes",
                "3",
                "--seed",
                "0",
                "--num-envs",
                str(num_envs),
                "--execution",
                execution,
                "--max-steps",
                "10",
                "--videos",
                "0",
                "--out",
                str(tmp_path / f"{num_envs}_{execution}"),
                "--quiet",
            ]
        )
        return evaluate(args)

    for execution in ("chunk", "ensemble"):
        batched, single = run(3, execution), run(1, execution)
        b, s = batched["tasks"]["reach"], single["tasks"]["reach"]
        assert b["episode_returns"] == s["episode_returns"] and b["episode_steps"] == s["episode_steps"]
        assert batched["mean_batch_size"] > 1 and single["mean_batch_size"] == 1
        # chunk: one call per 4 steps for all envs; ensemble: one per step
        assert batched["model_calls"] == (3 if execution == "chunk" else 10)


def test_model_policy_execution_strategies_and_sticky_gripper(mw_checkpoint):
    import torch
    from transformers import AutoModel, AutoProcessor

    from spatialvla.sim.policies import ModelBatchPolicy

    proc = AutoProcessor.from_pretrained(str(mw_checkpoint), trust_remote_code=True)
    model = AutoModel.from_pretrained(str(mw_checkpoint), trust_remote_code=True, dtype=torch.float32).eval()
    env = MetaWorldEnv("reach", seed=0, split="heldout", camera=CameraSpec("corner4", 64))
    try:
        obs, _ = env.reset()
        calls = {}
        for execution, k in (("chunk", None), ("receding", 2), ("receding", 1)):
            pol = ModelBatchPolicy(model, proc, execution=execution, replan_every=k)
            pol.reset(1)
            for _ in range(8):
                pol.act([obs])
            calls[(execution, k)] = pol.num_model_calls
        assert calls == {("chunk", None): 2, ("receding", 2): 4, ("receding", 1): 8}
        with pytest.raises(ValueError, match="replan_every"):
            ModelBatchPolicy(model, proc, execution="receding", replan_every=9)
        with pytest.raises(ValueError, match="execution"):
            ModelBatchPolicy(model, proc, execution="chunks")
        with pytest.raises(ValueError, match="ensemble_decay"):
            ModelBatchPolicy(model, proc, execution="ensemble", ensemble_decay=float("nan"))
        # sticky gripper: after a change the new value is held for n steps whatever the model says
        pol = ModelBatchPolicy(model, proc, sticky_gripper=3)
        pol.reset(1)
        commanded = [1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0]
        held = [pol._sticky(0, np.array([0, 0, 0, 0, 0, 0, g], np.float64))[6] for g in commanded]
        assert held == [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]
    finally:
        env.close()


def test_blank_checks_feed_constant_images_and_depths(mw_checkpoint):
    """--blank-image / --blank-depth: what reaches the model no longer depends on the scene."""
    import torch
    from transformers import AutoModel, AutoProcessor

    from spatialvla.sim.policies import ModelBatchPolicy, blank_depth

    proc = AutoProcessor.from_pretrained(str(mw_checkpoint), trust_remote_code=True)
    model = AutoModel.from_pretrained(str(mw_checkpoint), trust_remote_code=True, dtype=torch.float32).eval()
    env = MetaWorldEnv("reach", seed=0, split="heldout", camera=CameraSpec("corner4", 64))
    try:
        a, _ = env.reset(options={"config_index": 0})
        b, _ = env.reset(options={"config_index": 1})
    finally:
        env.close()
    assert not np.array_equal(a["depth_m"], b["depth_m"])
    plain = ModelBatchPolicy(model, proc)
    assert plain.observed_image(a) is a["image"] and plain.observed_depth(a) is a["depth_m"]
    both = ModelBatchPolicy(model, proc, blank_images=True, blank_depths=True)
    for obs in (a, b):
        image, depth_m = both.observed_image(obs), both.observed_depth(obs)
        assert image.shape == obs["image"].shape and np.all(image == 128)
        valid = obs["depth_m"][obs["depth_m"] > 0]
        assert depth_m.shape == obs["depth_m"].shape and np.all(depth_m == np.float32(np.median(valid)))
    # another scene (b's image, a's depth shifted: a different map with the same median) gives the same chunk
    other = {**a, "image": b["image"], "depth_m": np.roll(a["depth_m"], 7, axis=1)}
    assert not np.array_equal(other["depth_m"], a["depth_m"])
    np.testing.assert_array_equal(both.predict_chunks([a]), both.predict_chunks([other]))
    with pytest.raises(ValueError, match="no valid pixel"):
        blank_depth(np.zeros((4, 4), np.float32))
