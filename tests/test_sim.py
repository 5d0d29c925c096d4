"""MetaWorld harness: action mapping, geometry of RGB-D + K, configurations, collection, evaluation."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("metaworld", reason="the [sim] extra is not installed")

from spatialvla.ego3d import backproject_patches  # noqa: E402
from spatialvla.sim.metaworld_env import (  # noqa: E402
    ACTION_SCALE_M,
    CameraSpec,
    MetaWorldEnv,
    from_metaworld_action,
    task_configurations,
    to_metaworld_action,
)

WORKSPACE_CROP = (0.14, 0.28, 0.68, 0.68)
VISIBLE_GROUPS = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # geom groups MuJoCo renders by default


# ------------------------------------------------------------------------------------------- actions
def test_action_mapping_is_an_exact_inverse_on_the_box():
    rng = np.random.default_rng(0)
    mw = rng.uniform(-1, 1, size=(1000, 4)).astype(np.float32)
    ours = from_metaworld_action(mw)
    assert ours.shape == (1000, 7) and ours.dtype == np.float32
    np.testing.assert_allclose(to_metaworld_action(ours), mw, atol=1e-5)
    assert np.all(ours[:, 3:6] == 0)  # no rotation in MetaWorld
    # units: +1 MetaWorld = +1 cm per step; effort +1 (close) = gripper 0, effort -1 (open) = gripper 1
    np.testing.assert_allclose(from_metaworld_action([1, -1, 0.5, 1.0]), [0.01, -0.01, 0.005, 0, 0, 0, 0.0])
    np.testing.assert_allclose(from_metaworld_action([0, 0, 0, -1.0])[6], 1.0)
    # experts exceed the box: the stored action is what the simulator executes (clipped)
    np.testing.assert_allclose(
        from_metaworld_action([3.0, -2.0, 0, 5.0]), [ACTION_SCALE_M, -ACTION_SCALE_M, 0, 0, 0, 0, 0]
    )


def test_action_mapping_rejects_bad_actions():
    with pytest.raises(ValueError, match="7-D"):
        to_metaworld_action(np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        to_metaworld_action(np.array([np.nan, 0, 0, 0, 0, 0, 1]))


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="valid tasks: .*reach"):
        task_configurations("reech", 1)


# ------------------------------------------------------------------------------------- configurations
def test_heldout_configurations_never_repeat_training_ones():
    for seed in (0, 1):
        train = [c.data for c in task_configurations("reach", 60, seed=seed, split="train")]
        for other in (0, 1, 2):
            held = [c.data for c in task_configurations("reach", 60, seed=other, split="heldout")]
            assert not set(train) & set(held)
    assert len(set(c.data for c in task_configurations("push", 60, seed=0))) >= 50


# ------------------------------------------------------------------------------------------- geometry
def _camera_point(T_world_from_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    return T_world_from_cam[:3, :3].T @ (np.asarray(p_world) - T_world_from_cam[:3, 3])


def _project(K: np.ndarray, p_cam: np.ndarray) -> tuple[float, float]:
    uvw = K.astype(np.float64) @ p_cam
    return uvw[0] / uvw[2], uvw[1] / uvw[2]


@pytest.mark.parametrize(
    "spec",
    [CameraSpec("corner4", 224), CameraSpec("corner4", 128, crop=WORKSPACE_CROP)],
    ids=["224", "128crop"],
)
def test_gripper_projects_onto_its_own_depth_and_image_is_upright(spec):
    import mujoco

    env = MetaWorldEnv("reach", seed=0, camera=spec)
    try:
        obs, _ = env.reset(options={"config_index": 3})
        mw = env.unwrapped_metaworld
        checked = 0
        for step in range(40):
            if step % 8 == 0:
                K = obs["intrinsic"]
                size = obs["image"].shape[0]
                assert obs["image"].shape == (size, size, 3) and obs["depth_m"].shape == (size, size)
                # the K of *this* image: a centred principal point only without a crop
                T = env.renderer.camera_pose(mw.data)
                points = (
                    backproject_patches(
                        torch.from_numpy(obs["depth_m"].copy())[None, None],
                        torch.from_numpy(K.copy()),
                        patch_size=1,
                        reso=1,
                    )[0]
                    .numpy()
                    .reshape(size, size, 3)
                )  # the model's own back-projection, camera frame
                # the fingertip sites sit inside the finger pads, ~1 cm behind the surface the camera sees
                for site in ("rightEndEffector", "leftEndEffector"):
                    p_cam = _camera_point(T, mw.data.site(site).xpos)
                    u, v = (int(c) for c in _project(K, p_cam))
                    assert 0 <= u < size and 0 <= v < size, (site, u, v)
                    near = points[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2].reshape(
                        -1, 3
                    )  # pixel rounding
                    err_m = np.linalg.norm(near - p_cam, axis=1).min()
                    assert err_m < 0.012, (site, step, err_m)
                # upright: a point 10 cm above the hand is higher in the image (smaller row)
                hand = mw.data.site("mocap").xpos
                _, v0 = _project(K, _camera_point(T, hand))
                _, v1 = _project(K, _camera_point(T, hand + np.array([0, 0, 0.1])))
                assert v1 < v0 - 2
                # independent reference: MuJoCo's ray caster through pixel centres
                rng = np.random.default_rng(step)
                for u, v in rng.integers(0, size, size=(30, 2)):
                    ray_cam = np.linalg.solve(K.astype(np.float64), [u + 0.5, v + 0.5, 1.0])
                    ray_world = T[:3, :3] @ ray_cam
                    geom = np.zeros(1, np.int32)
                    t = mujoco.mj_ray(mw.model, mw.data, T[:3, 3], ray_world, VISIBLE_GROUPS, 1, -1, geom)
                    depth = obs["depth_m"][v, u]
                    if t < 0 or depth == 0:  # background or a site the ray caster skips
                        continue
                    if spec.crop is None:  # nearest-neighbour resampling moves depth by < 1 px otherwise
                        assert abs(t - depth) < 2e-3, (u, v, t, depth)
                    checked += 1
            obs, *_ = env.step(env.expert_action())
        assert checked > 40
    finally:
        env.close()


def test_depth_background_is_invalid_and_metric():
    env = MetaWorldEnv("button-press-topdown", seed=0, image_size=96)
    try:
        obs, _ = env.reset()
        d = obs["depth_m"]
        assert d.dtype == np.float32 and (d == 0).any() and np.isfinite(d).all()
        valid = d[d > 0]
        assert 0.3 < valid.min() and valid.max() < env.renderer.spec.max_depth_m
        f = 48 / np.tan(np.deg2rad(30))  # corner4 fovy 60 at 96 px
        np.testing.assert_allclose(obs["intrinsic"], [[f, 0, 48], [0, f, 48], [0, 0, 1]], rtol=1e-6)
    finally:
        env.close()


# ------------------------------------------------------------------------------------- experts + eval
def _eval_args(tmp_path, **kw):
    from spatialvla.sim.evaluate import build_parser

    argv = [
        "--policy",
        "expert",
        "--tasks",
        "reach",
        "--episodes",
        "3",
        "--out",
        str(tmp_path / "ev"),
        "--quiet",
    ]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", *([str(x) for x in v] if isinstance(v, list) else [str(v)])]
    return build_parser().parse_args(argv)


def test_eval_camera_comes_from_the_checkpoint_and_an_explicit_one_overrides_it_with_a_warning(tmp_path):
    import warnings

    from spatialvla.sim.evaluate import camera_for_policy

    trained = {"name": "corner4", "image_size": 128, "crop": [0.14, 0.28, 0.68, 0.68]}
    (tmp_path / "metaworld.json").write_text(json.dumps({"camera": trained}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checkpoint's own camera, or the same values given again: silent
        for given in [(None, None, None), ("corner4", 128, (0.14, 0.28, 0.68, 0.68))]:
            cam = camera_for_policy(str(tmp_path), *given)
            assert (cam.name, cam.image_size, cam.crop) == ("corner4", 128, (0.14, 0.28, 0.68, 0.68))
    centre = (0.157, 0.297, 0.645, 0.645)
    with pytest.warns(UserWarning, match=r"overrides the one .* was trained on.*crop"):
        cam = camera_for_policy(str(tmp_path), None, None, centre)
    assert (cam.name, cam.image_size, cam.crop) == ("corner4", 128, centre)
    with pytest.warns(UserWarning, match="image_size"):
        assert camera_for_policy(str(tmp_path), None, 96, None).image_size == 96
    bare = tmp_path / "bare"  # no metaworld.json: the command line's values, else corner4 / 224 / no crop
    bare.mkdir()
    cam = camera_for_policy(str(bare), None, None, None)
    assert (cam.name, cam.image_size, cam.crop) == ("corner4", 224, None)
    assert camera_for_policy(str(bare), "corner3", 64, centre).crop == centre


def test_eval_action_scale_comes_from_the_checkpoint_and_an_other_one_warns(tmp_path):
    import warnings

    from spatialvla.sim.evaluate import action_scale_for_policy
    from spatialvla.sim.metaworld_env import ACTION_SCALE_M

    (tmp_path / "metaworld.json").write_text(json.dumps({"camera": {}, "action_scale_m": 0.02}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert action_scale_for_policy(str(tmp_path), None) == 0.02
        assert action_scale_for_policy(str(tmp_path), 0.02) == 0.02
        assert action_scale_for_policy(str(tmp_path / "nothing"), 0.03) == 0.03  # no checkpoint record
        assert action_scale_for_policy(str(tmp_path / "nothing"), None) == ACTION_SCALE_M
    with pytest.warns(UserWarning, match=r"--action-scale-m 0.01 overrides the 0.02 m"):
        assert action_scale_for_policy(str(tmp_path), 0.01) == 0.01


def test_expert_solves_every_shipped_task_through_the_harness(tmp_path):
    from spatialvla.sim.evaluate import evaluate

    tasks = ["reach", "push", "pick-place", "drawer-close", "button-press-topdown", "door-open"]
    args = _eval_args(tmp_path, tasks=tasks, episodes=3, num_envs=3, image_size=64, videos=1)
    report = evaluate(args)
    for task in tasks:
        r = report["tasks"][task]
        assert r["episodes"] == 3 and r["success_rate"] == 1.0, (task, r)
        assert r["ci95"][0] < 1.0 <= r["ci95"][1] + 1e-12
    on_disk = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert on_disk["tasks"]["reach"]["successes"] == 3
    videos = sorted(p.name for p in (tmp_path / "ev" / "videos").iterdir())
    assert "reach_ep000_success.mp4" in videos and "reach_ep000_success.gif" in videos


def test_random_policy_fails_and_is_deterministic(tmp_path):
    from spatialvla.sim.evaluate import evaluate

    a = evaluate(
        _eval_args(
            tmp_path, policy="random", tasks=["push"], episodes=3, max_steps=40, image_size=48, videos=0
        )
    )
    b = evaluate(
        _eval_args(
            tmp_path,
            policy="random",
            tasks=["push"],
            episodes=3,
            max_steps=40,
            image_size=48,
            videos=0,
            num_envs=1,
        )
    )
    assert a["tasks"]["push"]["success_rate"] == 0.0
    assert a["tasks"]["push"]["episode_returns"] == b["tasks"]["push"]["episode_returns"]


def test_wilson_interval_matches_closed_form():
    from scipy.stats import norm

    from spatialvla.sim.evaluate import wilson_interval

    z = norm.ppf(0.975)
    for k, n in ((0, 10), (5, 10), (10, 10), (37, 50)):
        lo, hi = wilson_interval(k, n)
        p = k / n
        # the Wilson bounds solve (p - x)^2 = z^2 x (1 - x) / n for x
        for x in (lo, hi):
            if 0 < x < 1:
                assert abs((p - x) ** 2 - z * z * x * (1 - x) / n) < 1e-12
        assert lo <= p <= hi


# ------------------------------------------------------------------------------------------- collection
def test_parse_episodes_defaults_overrides_and_errors():
    from spatialvla.sim.collect import parse_episodes

    tasks = ["reach", "push", "window-open"]
    assert parse_episodes(["5"], tasks) == {"reach": 5, "push": 5, "window-open": 5}
    assert parse_episodes(["5", "push=9"], tasks) == {"reach": 5, "push": 9, "window-open": 5}
    assert parse_episodes(["reach=1", "push=2", "window-open=3"], tasks) == {
        "reach": 1,
        "push": 2,
        "window-open": 3,
    }
    for bad, needle in [
        (["pick=3"], "not one of --tasks"),
        (["push=x"], "neither N nor TASK=N"),
        (["0"], "at least 1"),
        (["push=4"], "no count for ['reach', 'window-open']"),
    ]:
        with pytest.raises(ValueError, match=re.escape(needle)):
            parse_episodes(bad, tasks)


def test_noisy_rollout_labels_each_visited_state_with_the_clean_expert_action():
    """DART-style collection: the executed action is perturbed, the stored one is the expert's own action
    at the stored state (checked against a fresh expert), and the visited states differ from a clean run."""
    from spatialvla.sim.collect import rollout_expert
    from spatialvla.sim.policies import ExpertPolicy

    env = MetaWorldEnv("reach", 0, "train", CameraSpec("corner4", 32), max_episode_steps=60)
    noisy, _ = rollout_expert(env, 0, 40, action_noise_m=0.003, rng=np.random.default_rng(0))
    clean, _ = rollout_expert(env, 0, 40)
    env.close()
    expert = ExpertPolicy("reach")
    relabelled = np.stack([expert.select_action({"metaworld_obs": s}) for s in noisy["metaworld_obs"]])
    # the recorded vector is float32, the expert acted on the simulator's float64 one: ~1e-9 m apart
    np.testing.assert_allclose(noisy["action"], relabelled, rtol=0, atol=1e-8)
    # the stored robot state is the hand position and finger opening the expert saw, nothing more
    np.testing.assert_array_equal(noisy["observation.state"], noisy["metaworld_obs"][:, :4])
    n = min(len(noisy["action"]), len(clean["action"]))
    assert np.abs(noisy["observation.state"][1:n, :3] - clean["observation.state"][1:n, :3]).max() > 1e-3
    assert np.abs(noisy["action"][:, :3]).max() <= ACTION_SCALE_M
    with pytest.raises(ValueError, match="needs an rng"):
        rollout_expert(MetaWorldEnv("reach", 0, "train", CameraSpec("corner4", 32)), 0, 5, 0.003)


# ------------------------------------------------------------------------------------ another robot's step
def test_action_mapping_follows_the_robot_step():
    mw = np.random.default_rng(1).uniform(-1, 1, size=(100, 4)).astype(np.float32)
    ours = from_metaworld_action(mw, scale_m=0.015)
    np.testing.assert_allclose(ours[:, :3], mw[:, :3] * 0.015, rtol=1e-6)
    np.testing.assert_allclose(to_metaworld_action(ours, scale_m=0.015), mw, atol=1e-5)


def test_faster_robot_moves_further_per_step_and_its_expert_still_solves_reach(tmp_path):
    from spatialvla.sim.evaluate import evaluate
    from spatialvla.sim.metaworld_env import MetaWorldEnv

    moved = {}
    for scale in (0.01, 0.015):
        env = MetaWorldEnv("reach", image_size=32, action_scale_m=scale)
        assert env.unwrapped_metaworld.action_scale == scale and env.action_space.high[0] == np.float32(scale)
        obs, _ = env.reset(options={"config_index": 0})
        start = obs["state"][:3].copy()
        for _ in range(15):  # a full-box step along +x: the mocap target moves `scale` metres per step
            obs, *_ = env.step(np.array([1.0, 0, 0, 0, 0, 0, 1.0]))
        moved[scale] = float(obs["state"][0] - start[0])
        env.close()
    assert moved[0.015] / moved[0.01] == pytest.approx(1.5, rel=0.15)
    with pytest.raises(ValueError, match="action_scale_m must be a positive number of metres"):
        MetaWorldEnv("reach", image_size=32, action_scale_m=0.0)
    report = evaluate(
        _eval_args(tmp_path, episodes=3, num_envs=3, image_size=48, videos=0, action_scale_m=0.015)
    )
    assert report["tasks"]["reach"]["success_rate"] == 1.0 and report["action_scale_m"] == 0.015


def test_eval_without_a_server_points_to_the_remote_command():
    """``spatialvla-eval`` runs the policy in this process (sim never imports serve); ``--server`` names the
    command that takes the chunks from a policy server."""
    from spatialvla.sim.evaluate import main

    with pytest.raises(SystemExit, match="spatialvla-eval-remote --server"):
        main(["--policy", "expert", "--tasks", "reach", "--out", "unused", "--server", "ws://127.0.0.1:1"])


# ------------------------------------------------------------------------------------------- input checks
def test_annotate_marks_go_on_an_amber_band_and_leave_the_frame_otherwise_unchanged():
    from spatialvla.sim.video import MARK_BAND_RGB, MARK_TEXT_RGB, annotate

    frame = np.random.default_rng(0).integers(0, 256, (40, 48, 3), dtype=np.uint8)
    plain = annotate(frame, ["instruction"])
    marked = annotate(frame, ["instruction"], marks=["POLICY SEES A BLANK IMAGE"])
    assert plain.shape == marked.shape == (80, 96, 3)
    band = 12 + 4  # one mark line
    np.testing.assert_array_equal(plain[-band:], np.repeat(np.repeat(frame, 2, 0), 2, 1)[-band:])
    bottom = marked[-band + 1 :].reshape(-1, 3)
    is_band = (bottom == MARK_BAND_RGB).all(1)
    is_text = np.abs(bottom.astype(int) - MARK_TEXT_RGB).max(1) < 60
    assert is_band.mean() > 0.5 and is_text.sum() > 20  # an amber band with yellow letters on it
    np.testing.assert_array_equal(plain[:-band], marked[:-band])  # the rest is the real scene


def test_blank_image_videos_carry_the_mark_and_the_policy_sees_grey(tmp_path):
    from spatialvla.sim.evaluate import evaluate, input_check_marks
    from spatialvla.sim.policies import ChunkBatchPolicy
    from spatialvla.sim.video import MARK_BAND_RGB, read_mp4

    seen = []

    def still(observations):  # a real predictor: records the images it is given, asks for no motion
        seen.extend(o["image"] for o in observations)
        return np.zeros((len(observations), 4, 7))

    args = _eval_args(tmp_path, episodes=1, num_envs=1, image_size=48, videos=1, max_steps=6)
    args.blank_image = True
    policy = ChunkBatchPolicy(still, 4, blank_images=True)
    report = evaluate(args, policy=policy)
    assert report["blank_image"] is True and seen
    assert all((img == 128).all() for img in seen)  # the policy saw a constant grey image
    video = read_mp4(next((tmp_path / "ev" / "videos").glob("*.mp4")))
    band = video[:, -12:, :, :].reshape(-1, 3).astype(int)  # the band (video compression: colours near)
    assert (np.abs(band - MARK_BAND_RGB).max(1) < 40).mean() > 0.5
    assert input_check_marks(False, False) == [] and len(input_check_marks(True, True)) == 2


def test_blank_image_with_the_expert_is_an_error(tmp_path):
    from spatialvla.sim.evaluate import evaluate

    args = _eval_args(tmp_path, episodes=1)
    args.blank_image = True
    with pytest.raises(ValueError, match="looks at no image"):
        evaluate(args)
    assert not (tmp_path / "ev").exists()
