"""SpatialVLA as a LeRobot policy (the ``lerobot_policy_spatialvla`` plugin) through LeRobot's own tools.

- ``lerobot-train --policy.type=spatialvla`` trains a tiny new model for a few steps on CPU on a dataset
  written by ``spatialvla-dataset synthetic`` (its RGB video, LeRobot depth video, K feature and tasks);
  statistics and grids come from that dataset;
- the checkpoint's ``pretrained_model/spatialvla`` folder loads with transformers' Auto classes (the
  folder's own remote code) and predicts what the LeRobot policy predicts;
- ``select_action`` executes chunks (``n_action_steps``) and maps the action onto MetaWorld's;
- ``lerobot-eval`` runs the checkpoint for one episode in LeRobot's MetaWorld env (its fixed 500-step
  horizon shortened for CI; the untrained model's success is expected to be 0);
- several cameras and the robot state: ``lerobot-train`` on a 2-camera dataset (per-camera depth, K,
  extrinsics, a 4-D state) builds a 2-view robot-frame model with a state token; the policy predicts what
  the processor's named camera form predicts, ``select_action`` runs, and bad configs / batches are named.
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

from spatialvla.lerobot_io import LeRobotWriter, synthetic_episode  # noqa: E402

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


# ---------------------------------------------------------------------------------------------- several cameras
MV_REPO = "local/mv"
MV_CAMERAS = {"front": (32, 40), "wrist": (32, 32)}  # name: (H, W)
MV_IMAGES = [f"observation.images.{c}" for c in MV_CAMERAS]
MV_EXTRINSICS = [f"observation.extrinsic.{c}" for c in MV_CAMERAS]
STATE = "observation.state"
MV_STEPS = 2


def _T_robot_from_cam(yaw: float, t_m) -> np.ndarray:
    """(16,) float32 row-major rigid T: a camera looking down (x flipped about robot x) turned by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = t_m
    return T.reshape(16).astype(np.float32)


def _mv_features() -> dict[str, dict]:
    features = {"action": {"dtype": "float32", "shape": [7], "names": None}}
    for cam, (h, w) in MV_CAMERAS.items():
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
        }
        features[f"observation.depth.{cam}"] = {
            "dtype": "uint16",
            "shape": [h, w],
            "names": ["height", "width"],
        }
        features[f"observation.intrinsic.{cam}"] = {"dtype": "float32", "shape": [3, 3], "names": None}
        features[f"observation.extrinsic.{cam}"] = {"dtype": "float32", "shape": [16], "names": None}
    features[STATE] = {
        "dtype": "float32",
        "shape": [4],
        "names": ["hand_x", "hand_y", "hand_z", "gripper_opening"],
    }
    return features


@pytest.fixture(scope="module")
def multiview_root(tmp_path_factory) -> Path:
    """A 2-camera dataset (LeRobot depth videos, flat [9] K and [16] T_robot_from_cam per camera, a [4]
    state; 2 episodes of 6 frames) written by the package's LeRobotWriter."""
    rng = np.random.default_rng(1)
    writer = LeRobotWriter(
        tmp_path_factory.mktemp("multiview") / "mv", 10, _mv_features(), robot_type="synthetic"
    )
    for e, task in enumerate(["push the button", "open the drawer"]):
        length, frames = 6, {}
        for cam, (h, w) in MV_CAMERAS.items():
            K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]], np.float32)
            ep = synthetic_episode(length, h, w, rng, K=K)
            frames["action"] = ep["action"]
            frames[f"observation.images.{cam}"] = ep["observation.images.image"]
            frames[f"observation.depth.{cam}"] = ep["observation.depth"]
            frames[f"observation.intrinsic.{cam}"] = ep["observation.intrinsic"]
        frames["observation.extrinsic.front"] = np.repeat(
            _T_robot_from_cam(0.0, [0, 0.6, 0.8])[None], length, 0
        )
        frames["observation.extrinsic.wrist"] = np.stack(
            [_T_robot_from_cam(0.2 * k + e, [0.05 * k, 0.5, 0.3]) for k in range(length)]
        )
        frames[STATE] = np.concatenate(
            [rng.uniform(-0.5, 0.5, (length, 3)), rng.uniform(0, 1, (length, 1))], 1
        ).astype(np.float32)
        writer.add_episode(frames, task)
    return writer.finalize()


@pytest.fixture(scope="module")
def multiview_trained(multiview_root, tmp_path_factory) -> tuple[Path, str]:
    """(pretrained_model folder, log) of a 2-step lerobot-train run with two cameras, extrinsics and state."""
    out = tmp_path_factory.mktemp("train_mv") / "run"
    run = run_cli(
        [
            str(BIN / "lerobot-train"), "--policy.type=spatialvla", f"--dataset.repo_id={MV_REPO}",
            f"--dataset.root={multiview_root}", "--dataset.video_backend=pyav", f"--output_dir={out}",
            f"--policy.image_keys=[{','.join(MV_IMAGES)}]", f"--policy.extrinsic_keys=[{','.join(MV_EXTRINSICS)}]",
            f"--policy.state_key={STATE}", "--policy.ego3d_center_m=[0,0.6,0.15]", "--policy.ego3d_scale_m=0.5",
            "--policy.depth_model=false", f"--steps={MV_STEPS}", "--batch_size=2", f"--save_freq={MV_STEPS}",
            "--log_freq=1", "--num_workers=0", "--policy.device=cpu", "--wandb.enable=false", "--seed=0",
        ],
        out.parent,
    )  # fmt: skip
    return out / "checkpoints" / "last" / "pretrained_model", run.stdout + run.stderr


@pytest.fixture(scope="module")
def multiview_policy(multiview_trained):
    from lerobot_policy_spatialvla.modeling_spatialvla import SpatialVLAPolicy

    return SpatialVLAPolicy.from_pretrained(multiview_trained[0])


@pytest.fixture(scope="module")
def multiview_items(multiview_root) -> list[dict]:
    """Frames of the 2-camera dataset as LeRobot's loader returns them, each a batch of one."""
    ds = LeRobotsDataset(
        MV_REPO,
        root=multiview_root,
        video_backend="pyav",
        delta_timestamps={"action": [i / 10 for i in range(CHUNK)]},
    )
    return [{k: v[None] if isinstance(v, torch.Tensor) else [v] for k, v in ds[i].items()} for i in (0, 7)]


def test_lerobot_train_builds_a_multicamera_state_model(multiview_trained, multiview_root):
    folder, log = multiview_trained
    losses = [float(v) for v in re.findall(r"\bloss:(\S+)", log)]
    assert len(losses) == MV_STEPS and all(math.isfinite(v) and v > 0 for v in losses), log[-3000:]
    config = json.loads((folder / "config.json").read_text())
    # per-camera depth and K resolved from the dataset's observation.<group>.<cam> features
    assert config["image_keys"] == MV_IMAGES and config["extrinsic_keys"] == MV_EXTRINSICS
    assert config["depth_keys"] == [f"observation.depth.{c}" for c in MV_CAMERAS]
    assert config["intrinsic_keys"] == [f"observation.intrinsic.{c}" for c in MV_CAMERAS]
    assert (config["state_key"], config["depth_unit"], config["image_key"]) == (STATE, "mm", None)
    model = json.loads((folder / "spatialvla" / "config.json").read_text())
    assert (model["num_views"], model["use_extrinsics"], model["state_dim"]) == (2, True, 4)
    np.testing.assert_allclose(model["ego3d_center_m"], [0, 0.6, 0.15])
    assert model["ego3d_scale_m"] == 0.5
    proc = json.loads((folder / "spatialvla" / "processor_config.json").read_text())
    assert (proc["camera_names"], proc["state_dim"]) == (list(MV_CAMERAS), 4)
    states = np.stack(LeRobotsDataset(MV_REPO, root=multiview_root, video_backend="pyav").hf_dataset[STATE])
    stats = proc["statistics"][MV_REPO]["state"]
    assert set(stats) == {"q01", "q99", "mean", "std", "min", "max"}
    np.testing.assert_allclose(stats["q01"], np.quantile(states, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["q99"], np.quantile(states, 0.99, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["min"], states.min(0), rtol=1e-6)


def test_multicamera_policy_predicts_as_the_processors_named_form(multiview_policy, multiview_items):
    """The policy's batch -> observation dicts -> processor_inputs route against the processor called by hand
    with ``{camera: ...}`` inputs (depth in mm, K, T_robot_from_cam, raw state)."""
    policy = multiview_policy
    processor, names = policy.processor, list(MV_CAMERAS)
    for batch in multiview_items:
        by_camera = {
            "images": {c: [(batch[f"observation.images.{c}"][0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()]
                       for c in names},
            "depth": {c: [batch[f"observation.depth.{c}"][0, 0].numpy()] for c in names},
            "intrinsic": {c: [batch[f"observation.intrinsic.{c}"][0].numpy().reshape(3, 3)] for c in names},
            "extrinsic": {c: [batch[f"observation.extrinsic.{c}"][0].numpy().reshape(4, 4)] for c in names},
        }  # fmt: skip
        inputs = processor(
            **by_camera, text=batch["task"], depth_unit="mm", state=batch[STATE].numpy(), unnorm_key=MV_REPO
        )
        assert tuple(inputs["pixel_values"].shape[:2]) == (1, 2) and tuple(inputs["state"].shape) == (1, 4)
        with torch.no_grad():
            expected = policy.model.predict_action(**inputs, processor=processor, unnorm_key=MV_REPO).actions
        ours = policy.predict_action_chunk(batch)
        assert ours.shape == (1, CHUNK, 7)
        torch.testing.assert_close(ours, expected, rtol=0, atol=0)
        loss, metrics = policy.forward(batch)  # the training path on LeRobot's own batch
        assert math.isfinite(float(loss)) and 0 <= metrics["action_accuracy"] <= 1
    policy.reset()
    taken = torch.cat([policy.select_action(multiview_items[1]) for _ in range(CHUNK + 1)])
    assert taken.shape == (CHUNK + 1, 7) and torch.isfinite(taken).all()
    torch.testing.assert_close(
        taken[:CHUNK], policy.predict_action_chunk(multiview_items[1])[0], rtol=0, atol=0
    )


def test_multicamera_batches_missing_an_input_are_named(multiview_policy, multiview_items):
    batch = dict(multiview_items[0])
    for key in (MV_IMAGES[1], STATE, MV_EXTRINSICS[0], "observation.intrinsic.wrist"):
        partial = {k: v for k, v in batch.items() if k != key}
        with pytest.raises(KeyError, match=re.escape(key)) as err:
            multiview_policy.predict_action_chunk(partial)
        assert "keys" in str(err.value) and MV_IMAGES[0] in str(err.value)
    # one camera's depth but not the other's: refused (the model has no ZoeDepth)
    with pytest.raises(KeyError, match="observation.depth.wrist"):
        multiview_policy.predict_action_chunk(
            {k: v for k, v in batch.items() if k != "observation.depth.wrist"}
        )
    # a config whose cameras / state do not match the model's
    from lerobot_policy_spatialvla.modeling_spatialvla import SpatialVLAPolicy

    model, processor = multiview_policy.model, multiview_policy.processor
    for change, message in (
        ({"state_key": None}, "4-D robot state"),
        ({"extrinsic_keys": None}, "needs camera extrinsics"),
        ({"image_keys": MV_IMAGES[:1], "depth_keys": None, "intrinsic_keys": None, "extrinsic_keys": MV_EXTRINSICS[:1]},
         "takes 2 camera"),
    ):  # fmt: skip
        config = dataclasses.replace(multiview_policy.config, **change)
        with pytest.raises(ValueError, match=message):
            SpatialVLAPolicy(config, model=model, processor=processor)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"image_keys": MV_IMAGES, "depth_keys": ["observation.depth.front"]}, r"depth_keys has 1 entries .* one per camera"),
        ({"extrinsic_keys": MV_EXTRINSICS}, r"extrinsic_keys list one feature per camera of --policy.image_keys"),
        ({"image_keys": MV_IMAGES, "image_key": MV_IMAGES[0]}, r"drop the one-camera options \['--policy.image_key'\]"),
        ({"image_keys": MV_IMAGES, "intrinsic": np.eye(3).tolist()}, r"one-camera options \['--policy.intrinsic'\]"),
        ({"image_keys": "observation.images.front"}, r"image_keys is a list of feature names"),
        ({"image_keys": [MV_IMAGES[0], MV_IMAGES[0]]}, r"more than once"),
        ({"image_keys": ["observation.images.front", "front"]}, r"camera names \['front', 'front'\]"),
        ({"image_keys": []}, r"image_keys is empty"),
        ({"image_keys": MV_IMAGES, "intrinsic_key": "observation.K"}, r"one-camera options \['--policy.intrinsic_key'\]"),
        ({"image_keys": MV_IMAGES, "depth_keys": ["observation.depth.front"] * 2}, r"--policy.depth_keys names .* more than once"),
        ({"state_key": ""}, r"state_key is a feature name"),
    ],
)  # fmt: skip
def test_the_config_names_bad_camera_options(options, message):
    from lerobot_policy_spatialvla.configuration_spatialvla import SpatialVLAConfig

    with pytest.raises(ValueError, match=message):
        SpatialVLAConfig(**options)


def test_the_config_leaves_per_camera_intrinsics_to_the_dataset():
    """Several cameras without ``intrinsic_keys`` are a valid config: K defaults to the dataset's
    ``observation.intrinsic.<cam>`` features, checked when the dataset is known."""
    from lerobot_policy_spatialvla.configuration_spatialvla import SpatialVLAConfig

    config = SpatialVLAConfig(image_keys=MV_IMAGES, extrinsic_keys=MV_EXTRINSICS)
    assert config.camera_keys == MV_IMAGES and config.intrinsic_keys is None


def test_the_dataset_check_names_unknown_cameras_and_state(multiview_root):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    meta = LeRobotDatasetMetadata(MV_REPO, root=multiview_root)
    for options, message in (
        ({"image_keys": [MV_IMAGES[0], "observation.images.top"]}, r"'observation.images.top' is not a camera"),
        ({"image_keys": MV_IMAGES, "state_key": "observation.joints"}, r"state_key 'observation.joints' .* state-like"),
        ({"image_keys": MV_IMAGES, "intrinsic_keys": ["observation.intrinsic.front", "observation.K"]},
         r"\['observation.K'\] are not dataset features"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            make_policy(make_policy_config("spatialvla", device="cpu", **options), ds_meta=meta)
