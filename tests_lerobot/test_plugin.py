"""SpatialVLA as a LeRobot policy (the ``lerobot_policy_spatialvla`` plugin) through LeRobot's own tools.

- ``lerobot-train --policy.type=spatialvla`` trains a tiny new model for a few steps on CPU on a dataset
  written by ``spatialvla-dataset synthetic`` (its RGB video, LeRobot depth video, K feature and tasks);
  statistics and grids come from that dataset;
- the checkpoint's ``pretrained_model/spatialvla`` folder loads with transformers' Auto classes (the
  folder's own remote code) and predicts what the LeRobot policy predicts;
- ``select_action`` executes chunks (``n_action_steps``) and maps the action onto MetaWorld's;
- ``lerobot-eval`` runs the checkpoint for one episode in LeRobot's MetaWorld env (its fixed 500-step
  horizon shortened for CI; the untrained model's success is expected to be 0).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import BIN, run_cli

pytest.importorskip("lerobot")

from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset as LeRobotsDataset  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_pre_post_processors  # noqa: E402
from lerobot.utils.import_utils import register_third_party_plugins  # noqa: E402

REPO_ID = "local/syn"
CAMERA, DEPTH, K = "observation.images.image", "observation.depth", "observation.intrinsic"
STEPS, CHUNK = 4, 4
#: MetaWorld steps of the CI episode (LeRobot's MetaworldEnv fixes 500; each step renders twice on CPU)
EVAL_STEPS = 8
#: runs lerobot-eval's own entry point with MetaworldEnv's horizon set to argv[1] steps
SHORT_EVAL = """
import sys
import lerobot.envs.metaworld as mw
steps = int(sys.argv.pop(1))
init = mw.MetaworldEnv.__init__
def short(self, *args, **kwargs):
    init(self, *args, **kwargs)
    self._max_episode_steps = steps
mw.MetaworldEnv.__init__ = short
from lerobot.scripts.lerobot_eval import main
main()
"""


@pytest.fixture(scope="module")
def trained(synthetic_root, tmp_path_factory) -> tuple[Path, str]:
    """(the last checkpoint's pretrained_model folder, the training log) of a 4-step lerobot-train run."""
    out = tmp_path_factory.mktemp("train") / "run"
    run = run_cli(
        [
            str(BIN / "lerobot-train"), "--policy.type=spatialvla", f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={synthetic_root}", "--dataset.video_backend=pyav", f"--output_dir={out}",
            f"--steps={STEPS}", "--batch_size=2", f"--save_freq={STEPS}", "--log_freq=1", "--num_workers=0",
            "--policy.device=cpu", "--wandb.enable=false", "--seed=0",
        ],
        out.parent,
    )  # fmt: skip
    return out / "checkpoints" / "last" / "pretrained_model", run.stdout + run.stderr


@pytest.fixture(scope="module")
def lerobot_items(synthetic_root) -> list[dict]:
    """Frames as LeRobot's own loader returns them, each as a batch of one (chunked actions included)."""
    ds = LeRobotsDataset(
        REPO_ID,
        root=synthetic_root,
        video_backend="pyav",
        delta_timestamps={"action": [i / 10 for i in range(CHUNK)]},
    )
    items = [ds[i] for i in (0, 5, 17)]
    return [{k: v[None] if isinstance(v, torch.Tensor) else [v] for k, v in item.items()} for item in items]


@pytest.fixture(scope="module")
def policy(trained):
    from lerobot_policy_spatialvla.modeling_spatialvla import SpatialVLAPolicy

    return SpatialVLAPolicy.from_pretrained(trained[0])


def test_lerobot_discovers_the_plugin():
    register_third_party_plugins()
    from lerobot_policy_spatialvla.modeling_spatialvla import SpatialVLAPolicy

    assert "spatialvla" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("spatialvla") is SpatialVLAPolicy


def test_training_runs_and_logs_finite_losses(trained):
    folder, log = trained
    losses = [float(v) for v in re.findall(r"\bloss:(\S+)", log)]
    assert len(losses) == STEPS, log[-3000:]
    assert all(math.isfinite(v) and v > 0 for v in losses), losses
    config = json.loads((folder / "config.json").read_text())
    # the dataset's keys, resolved when the policy was built: RGB camera, LeRobot depth video (mm), K
    assert (config["type"], config["image_key"], config["depth_key"], config["depth_unit"]) == (
        "spatialvla",
        CAMERA,
        DEPTH,
        "mm",
    )
    assert (config["intrinsic_key"], config["dataset_key"], config["chunk_size"]) == (K, REPO_ID, CHUNK)


def test_the_checkpoint_holds_a_transformers_folder(trained):
    from spatialvla.hub import HUB_FILES

    hf = trained[0] / "spatialvla"
    names = {p.name for p in hf.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "processor_config.json",
        "tokenizer.json",
        "README.md",
    } <= names
    assert set(HUB_FILES) <= names
    # LeRobot's policy config and processors stay beside it
    assert {"config.json", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        p.name for p in trained[0].iterdir()
    }


def test_statistics_and_grids_come_from_the_dataset(trained, synthetic_root):
    from spatialvla.normalization import normalize_actions
    from spatialvla.train.grids import fit_gaussians, gaussian_grids
    from spatialvla.train.presets import TINY_NUM_BINS

    proc = json.loads((trained[0] / "spatialvla" / "processor_config.json").read_text())
    actions = np.stack(
        LeRobotsDataset(REPO_ID, root=synthetic_root, video_backend="pyav").hf_dataset["action"]
    )
    stats = proc["statistics"][REPO_ID]["action"]
    np.testing.assert_allclose(stats["q01"], np.quantile(actions, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["q99"], np.quantile(actions, 0.99, axis=0), rtol=1e-6)
    # grids: Gaussians fitted on these actions normalised with these statistics (min_sigma 0.5)
    grids = gaussian_grids(
        fit_gaussians(normalize_actions(actions, stats)), num_bins=TINY_NUM_BINS, min_sigma=0.5
    )
    assert json.loads(json.dumps(grids.bin_policy)) == proc["bin_policy"]
    # the camera registered for the key is the dataset's K at its 64 x 64 resolution
    k0 = np.asarray(LeRobotsDataset(REPO_ID, root=synthetic_root, video_backend="pyav")[0][K]).reshape(3, 3)
    camera = proc["intrinsic_config"][REPO_ID]
    np.testing.assert_allclose(camera["intrinsic"], k0, rtol=1e-6)
    assert (camera["height"], camera["width"]) == (64, 64)


def test_auto_classes_load_the_checkpoint_and_predict_as_the_policy(trained, policy, lerobot_items):
    from transformers import AutoModel, AutoProcessor

    hf = trained[0] / "spatialvla"
    model = AutoModel.from_pretrained(hf, trust_remote_code=True).eval()
    processor = AutoProcessor.from_pretrained(hf, trust_remote_code=True)
    assert type(model).__module__.startswith("transformers_modules")  # the folder's own code
    stats = processor.statistics[REPO_ID]["action"]
    lo, hi, mask = (np.asarray(stats[k]) for k in ("q01", "q99", "mask"))
    for batch in lerobot_items:
        image = (batch[CAMERA][0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
        inputs = processor(
            images=[image], text=batch["task"], unnorm_key=REPO_ID, intrinsic=batch[K].numpy().reshape(1, 3, 3),
            depth=[batch[DEPTH][0, 0].numpy()], depth_unit="mm",
        )  # fmt: skip
        with torch.no_grad():
            auto = model.predict_action(**inputs, processor=processor, unnorm_key=REPO_ID).actions
        ours = policy.predict_action_chunk(batch)
        assert auto.shape == ours.shape == (1, CHUNK, 7)
        torch.testing.assert_close(auto, ours, rtol=0, atol=0)
        a = ours[0].numpy().astype(np.float64)
        # decoded grid cells lie inside [-1, 1]: un-normalised inside [q01, q99]; the gripper is 0 or 1
        assert ((a[:, mask] >= lo[mask] - 1e-6) & (a[:, mask] <= hi[mask] + 1e-6)).all()
        assert set(np.unique(a[:, ~mask])) <= {0.0, 1.0}


def test_a_run_can_start_from_a_spatialvla_checkpoint(trained, synthetic_root):
    """``--policy.pretrained_model``: the weights of that folder, the new dataset's statistics added."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    hf = trained[0] / "spatialvla"
    config = make_policy_config("spatialvla", pretrained_model=str(hf), dataset_key="robot/b", device="cpu")
    policy = make_policy(config, ds_meta=LeRobotDatasetMetadata(REPO_ID, root=synthetic_root))
    start = SpatialVLAForConditionalGeneration.from_pretrained(hf).state_dict()
    weights = policy.model.state_dict()
    assert weights.keys() == start.keys()
    assert all(torch.equal(weights[k], start[k]) for k in start)
    assert set(policy.processor.statistics) == {REPO_ID, "robot/b"}
    assert not policy.model.get_input_embeddings().weight.requires_grad  # the recipe's frozen text table


def test_select_action_executes_chunks_and_adapts_to_metaworld(policy, lerobot_items):
    from lerobot_policy_spatialvla.modeling_spatialvla import SpatialVLAPolicy

    batch = lerobot_items[1]
    chunk = policy.predict_action_chunk(batch)[0]
    policy.reset()
    calls = policy.executor.num_calls
    taken = torch.cat([policy.select_action(batch) for _ in range(CHUNK + 1)])
    assert policy.executor.num_calls - calls == 2  # one chunk of 4, then the next
    torch.testing.assert_close(taken[:CHUNK], chunk, rtol=0, atol=0)
    # receding horizon: 2 of every 4 actions executed
    config = dataclasses.replace(policy.config, n_action_steps=2, action_adapter="metaworld")
    receding = SpatialVLAPolicy(config, model=policy.model, processor=policy.processor)
    first = receding.select_action(batch)
    for _ in range(CHUNK):
        receding.select_action(batch)
    assert receding.executor.num_calls == 3
    # MetaWorld: xyz in units of its 1 cm action scale, effort +1 close / -1 open (gripper 1 = open)
    a = chunk[0].double()
    expected = torch.cat([a[:3] / 0.01, 1 - 2 * a[6:7]]).float()
    torch.testing.assert_close(first[0], expected)


def test_bad_batches_are_named(policy, lerobot_items):
    batch = dict(lerobot_items[0])
    image = batch.pop(CAMERA)
    with pytest.raises(KeyError, match="rename_map"):
        policy.predict_action_chunk({**batch, "observation.image": image})
    with pytest.raises(TypeError, match="instruction strings"):
        policy.predict_action_chunk({**batch, CAMERA: image, "task": torch.tensor([0])})
    # LeRobot's MetaWorld env takes 4-D actions: without the adapter the policy says which option to add
    config = dataclasses.replace(policy.config)
    config.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))}
    with pytest.raises(ValueError, match="action_adapter=metaworld"):
        config.validate_features()


def test_lerobot_processors_load_from_the_checkpoint(trained, policy, lerobot_items):
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(trained[0]))
    batch = dict(lerobot_items[2])
    chunk = policy.predict_action_chunk(pre(batch))
    torch.testing.assert_close(post(chunk), chunk)  # identity normalisation: actions leave as predicted


def test_lerobot_eval_runs_one_metaworld_episode(trained, tmp_path):
    out = tmp_path / "eval"
    run_cli(
        [
            sys.executable, "-c", SHORT_EVAL, str(EVAL_STEPS), f"--policy.path={trained[0]}", "--env.type=metaworld",
            "--env.task=reach-v3", "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false",
            "--policy.device=cpu", "--policy.action_adapter=metaworld",
            f'--rename_map={{"observation.image": "{CAMERA}"}}', f"--output_dir={out}",
        ],
        tmp_path,
    )  # fmt: skip
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 1
    assert overall["pc_success"] in (0.0, 100.0)
