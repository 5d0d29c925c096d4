"""MetaWorld with several cameras: observation layout, robot state, camera poses, cross-view geometry,
and multi-camera collection."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("metaworld", reason="the [sim] extra is not installed")

from spatialvla.sim.metaworld_env import (  # noqa: E402
    HAND_CAMERAS,
    STATE_NAMES,
    CameraSpec,
    MetaWorldEnv,
    make_envs,
)

CAMERA_KEYS = {"image", "depth_m", "intrinsic", "extrinsic"}
OPEN = np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)


def _step(env: MetaWorldEnv, dx_m: float = 0.0, dy_m: float = 0.0, dz_m: float = 0.0, gripper: float = 1.0):
    return env.step(np.array([dx_m, dy_m, dz_m, 0, 0, 0, gripper], np.float32))[0]


def _project(K: np.ndarray, T_world_from_cam: np.ndarray, p_world: np.ndarray) -> tuple[float, float, float]:
    """(u, v, z): continuous pixel coordinates and z-depth (metres) of a world point."""
    R, t = T_world_from_cam[:3, :3].astype(np.float64), T_world_from_cam[:3, 3].astype(np.float64)
    p_cam = R.T @ (np.asarray(p_world, np.float64) - t)
    uvw = K.astype(np.float64) @ p_cam
    return uvw[0] / uvw[2], uvw[1] / uvw[2], p_cam[2]


def _depth_at(depth_m: np.ndarray, u: float, v: float) -> float:
    """Bilinear depth at continuous pixel (u, v) from the pixel-centre samples; NaN unless all 4 are valid."""
    x, y = u - 0.5, v - 0.5
    col, row = int(np.floor(x)), int(np.floor(y))
    if not (0 <= row < depth_m.shape[0] - 1 and 0 <= col < depth_m.shape[1] - 1):
        return float("nan")
    patch = depth_m[row : row + 2, col : col + 2].astype(np.float64)
    if (patch <= 0).any():
        return float("nan")
    a, b = x - col, y - row
    weights = np.array([[(1 - a) * (1 - b), a * (1 - b)], [(1 - a) * b, a * b]])
    return float((weights * patch).sum())


def _backproject(
    K: np.ndarray, T_world_from_cam: np.ndarray, u: float, v: float, depth_m: float
) -> np.ndarray:
    """World point of pixel (u, v) at z-depth ``depth_m``: ``R (d K^-1 [u, v, 1]) + t``."""
    p_cam = depth_m * np.linalg.solve(K.astype(np.float64), np.array([u, v, 1.0]))
    return T_world_from_cam[:3, :3].astype(np.float64) @ p_cam + T_world_from_cam[:3, 3].astype(np.float64)


# ------------------------------------------------------------------------------------------- layout
def test_every_camera_fills_its_entry_and_the_first_the_single_camera_keys():
    specs = [CameraSpec("corner4", 64), CameraSpec("gripperPOV", 48)]
    env = MetaWorldEnv("push", camera=specs)
    try:
        obs, _ = env.reset(options={"config_index": 0})
        assert list(obs["cameras"]) == ["corner4", "gripperPOV"] == env.camera_names
        for spec in specs:
            cam = obs["cameras"][spec.name]
            s = spec.image_size
            assert set(cam) == CAMERA_KEYS
            assert cam["image"].shape == (s, s, 3) and cam["image"].dtype == np.uint8
            assert cam["depth_m"].shape == (s, s) and cam["depth_m"].dtype == np.float32
            assert cam["intrinsic"].shape == (3, 3) and cam["intrinsic"].dtype == np.float32
            assert cam["extrinsic"].shape == (4, 4) and cam["extrinsic"].dtype == np.float32
            np.testing.assert_allclose(cam["intrinsic"][:2, 2], [s / 2, s / 2])  # no crop: centred
            R = cam["extrinsic"][:3, :3].astype(np.float64)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)  # a rigid transform, right-handed
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
            np.testing.assert_array_equal(cam["extrinsic"][3], [0, 0, 0, 1])
        first = obs["cameras"]["corner4"]
        for key in ("image", "depth_m", "intrinsic"):
            np.testing.assert_array_equal(obs[key], first[key])
        assert obs["state"].shape == (4,) and obs["metaworld_obs"].shape == (39,)
        assert env.observation_space.contains(obs)
        assert env.render().shape == (64, 64, 3)
    finally:
        env.close()


def test_a_single_camera_keeps_its_keys_and_also_has_its_cameras_entry():
    env = MetaWorldEnv("reach", camera="corner4", image_size=32)
    try:
        obs, _ = env.reset(options={"config_index": 0})
        assert set(obs) == {
            "image",
            "depth_m",
            "intrinsic",
            "cameras",
            "state",
            "metaworld_obs",
            "instruction",
        }
        assert list(obs["cameras"]) == ["corner4"] and obs["image"].shape == (32, 32, 3)
        cam = obs["cameras"]["corner4"]
        np.testing.assert_array_equal(cam["image"], obs["image"])
        np.testing.assert_array_equal(cam["depth_m"], obs["depth_m"])
        np.testing.assert_array_equal(cam["intrinsic"], obs["intrinsic"])
        np.testing.assert_allclose(cam["extrinsic"], env.renderer.camera_pose(env.unwrapped_metaworld.data))
    finally:
        env.close()


def test_state_is_the_hand_position_and_finger_opening():
    env = MetaWorldEnv("push", camera=CameraSpec("corner4", 16))
    try:
        obs, _ = env.reset(options={"config_index": 1})
        mw = env.unwrapped_metaworld
        openings = []
        for t in range(25):
            state = obs["state"]
            assert state.shape == (len(STATE_NAMES),) and state.dtype == np.float32
            np.testing.assert_allclose(state[:3], mw.get_endeff_pos(), atol=1e-6)  # the hand body, metres
            np.testing.assert_allclose(state[:3], mw.data.body("hand").xpos, atol=1e-6)
            fingers_m = np.linalg.norm(mw.data.body("rightclaw").xpos - mw.data.body("leftclaw").xpos)
            assert state[3] == pytest.approx(np.clip(fingers_m / 0.1, 0, 1), abs=1e-6)
            np.testing.assert_array_equal(state, obs["metaworld_obs"][:4])
            openings.append(float(state[3]))
            obs = _step(env, dz_m=0.002, gripper=1.0 if t < 5 else 0.0)  # open, then close
        assert openings[4] > openings[-1] + 0.2  # closing the fingers lowers the opening
    finally:
        env.close()


def test_the_expert_reads_metaworld_obs_and_refuses_the_robot_state():
    from spatialvla.sim.policies import ExpertPolicy

    env = MetaWorldEnv("reach", camera=CameraSpec("corner4", 16))
    try:
        obs, _ = env.reset(options={"config_index": 0})
        expert = ExpertPolicy("reach")
        np.testing.assert_allclose(expert.select_action(obs), env.expert_action(), atol=1e-6)
        with pytest.raises(KeyError, match=re.escape("obs['metaworld_obs']")):
            expert.select_action({"state": obs["state"]})
        with pytest.raises(ValueError, match=re.escape("(39,) observation vector, got shape (4,)")):
            expert.select_action({"metaworld_obs": obs["state"]})
    finally:
        env.close()


# ------------------------------------------------------------------------------------------- poses
def test_hand_camera_follows_the_hand_and_corner_camera_stays_put():
    assert "gripperPOV" in HAND_CAMERAS
    env = MetaWorldEnv("push", camera=[CameraSpec("corner4", 32), CameraSpec("gripperPOV", 48)])
    try:
        obs, _ = env.reset(options={"config_index": 0})
        mw = env.unwrapped_metaworld
        hand0, T0 = (
            obs["state"][:3].astype(np.float64),
            obs["cameras"]["gripperPOV"]["extrinsic"].astype(np.float64),
        )
        corner0 = obs["cameras"]["corner4"]["extrinsic"].copy()
        image0 = obs["cameras"]["gripperPOV"]["image"].astype(np.int16)
        for _ in range(12):
            obs = _step(env, dx_m=0.01, dy_m=-0.005, dz_m=0.004)
        hand1, T1 = (
            obs["state"][:3].astype(np.float64),
            obs["cameras"]["gripperPOV"]["extrinsic"].astype(np.float64),
        )
        assert np.linalg.norm(hand1 - hand0) > 0.08  # the hand really moved
        # the camera rides on the hand: the same offset from the hand, the same orientation (MuJoCo track mode)
        np.testing.assert_allclose(T1[:3, 3] - hand1, T0[:3, 3] - hand0, atol=1e-5)
        np.testing.assert_allclose(T1[:3, :3], T0[:3, :3], atol=1e-6)
        np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], hand1 - hand0, atol=1e-5)
        cam_id = env.renderers[1].cam_id
        np.testing.assert_allclose(T1[:3, 3], mw.data.cam_xpos[cam_id], atol=1e-6)
        assert (
            np.abs(obs["cameras"]["gripperPOV"]["image"].astype(np.int16) - image0).mean() > 5
        )  # view changed
        np.testing.assert_array_equal(obs["cameras"]["corner4"]["extrinsic"], corner0)
    finally:
        env.close()


def test_hand_cameras_are_upright():
    """No 180-degree turn for the hand cameras: behindGripper sees up as up; gripperPOV looks down with the
    robot's forward (+y, away from the base) at the top of the image and +x to the right."""
    env = MetaWorldEnv("reach", camera=[CameraSpec("behindGripper", 64), CameraSpec("gripperPOV", 64)])
    try:
        obs, _ = env.reset(options={"config_index": 0})
        hand = obs["state"][:3].astype(np.float64)
        assert not any(r.rotate_180 for r in env.renderers)
        behind = obs["cameras"]["behindGripper"]
        _, v_hand, _ = _project(behind["intrinsic"], behind["extrinsic"], hand)
        _, v_above, _ = _project(behind["intrinsic"], behind["extrinsic"], hand + [0, 0, 0.1])
        assert v_above < v_hand - 5
        pov = obs["cameras"]["gripperPOV"]
        table = np.array([hand[0], hand[1], 0.0])
        u0, v0, _ = _project(pov["intrinsic"], pov["extrinsic"], table)
        u_fwd, v_fwd, _ = _project(pov["intrinsic"], pov["extrinsic"], table + [0, 0.05, 0])
        u_right, v_right, _ = _project(pov["intrinsic"], pov["extrinsic"], table + [0.05, 0, 0])
        assert v_fwd < v0 - 5 and abs(u_fwd - u0) < 2
        assert u_right > u0 + 5 and abs(v_right - v0) < 2
    finally:
        env.close()


def test_envs_of_one_task_share_one_renderer_per_camera():
    cameras = [CameraSpec("corner4", 32), "gripperPOV"]
    envs = make_envs("reach", 3, 0, "heldout", cameras, 20, 3)
    try:
        assert all(e.camera_names == ["corner4", "gripperPOV"] for e in envs)
        for i in range(2):
            assert envs[1].renderers[i] is envs[0].renderers[i] is envs[2].renderers[i]
        obs = [e.reset(options={"config_index": k})[0] for k, e in enumerate(envs)]
        # different configurations, same cameras: each env renders its own scene
        assert not np.array_equal(
            obs[0]["cameras"]["gripperPOV"]["image"], obs[1]["cameras"]["gripperPOV"]["image"]
        )
        for e, o in zip(envs, obs):
            T = o["cameras"]["gripperPOV"]["extrinsic"]
            np.testing.assert_allclose(
                T[:3, 3], e.unwrapped_metaworld.data.cam_xpos[e.renderers[1].cam_id], atol=1e-6
            )
    finally:
        for e in envs:
            e.close()
        envs[0].renderers[0].close()


def test_bad_camera_arguments_name_the_problem():
    with pytest.raises(ValueError, match=re.escape("unknown camera 'wrist'; this model has [")):
        MetaWorldEnv("reach", camera=["corner4", "wrist"], image_size=16)
    with pytest.raises(ValueError, match=re.escape("['corner4'] repeat")):
        MetaWorldEnv("reach", camera=["corner4", CameraSpec("corner4", 16)], image_size=16)
    with pytest.raises(ValueError, match="non-empty sequence"):
        MetaWorldEnv("reach", camera=[], image_size=16)
    env = MetaWorldEnv("reach", camera=CameraSpec("corner4", 16))
    try:
        with pytest.raises(ValueError, match="one renderer per camera, in order"):
            MetaWorldEnv("reach", camera=[CameraSpec("corner4", 16), "gripperPOV"], renderer=env.renderers)
    finally:
        env.close()


# ------------------------------------------------------------------------------------------- geometry
@pytest.mark.parametrize(
    "cameras",
    [("corner4", "gripperPOV"), ("corner4", "corner2", "corner3")],
    ids=["corner4+hand", "fixed"],
)
def test_a_scene_point_back_projects_to_one_world_position_in_every_view(cameras):
    """The top-face centre of the puck (a visible surface), projected with K and the extrinsic into each
    view, back-projected with that view's depth: every view lands on the same world point (sub-mm), at
    several hand positions (the hand camera's pose changes between them)."""
    env = MetaWorldEnv("push", camera=[CameraSpec(name, 224) for name in cameras])
    try:
        obs, _ = env.reset(options={"config_index": 0})
        mw = env.unwrapped_metaworld
        half_height_m = float(mw.model.geom("objGeom").size[1])  # an upright cylinder
        hand_cam_positions = []
        for step in range(41):
            if step % 8 == 0 and step > 0:
                top_m = mw.data.body("obj").xpos + np.array([0.0, 0.0, half_height_m])
                points = {}
                for name in cameras:
                    cam = obs["cameras"][name]
                    K, T = cam["intrinsic"], cam["extrinsic"]
                    u, v, z = _project(K, T, top_m)
                    size = cam["depth_m"].shape[0]
                    assert 1 <= u < size - 1 and 1 <= v < size - 1, (name, step, u, v)
                    depth = _depth_at(cam["depth_m"], u, v)
                    assert abs(depth - z) < 2e-3, (name, step, depth, z)  # visible: nothing in front of it
                    points[name] = _backproject(K, T, u, v, depth)
                    np.testing.assert_allclose(points[name], top_m, atol=2e-3)
                first = points[cameras[0]]
                for name in cameras[1:]:
                    assert np.linalg.norm(points[name] - first) < 2e-3, (name, step, points)
                hand_cam_positions.append(obs["cameras"][cameras[1]]["extrinsic"][:3, 3].copy())
            obs, *_ = env.step(env.expert_action())
        if cameras[1] in HAND_CAMERAS:  # the check ran at distinct poses of the moving camera
            spread_m = np.ptp(np.stack(hand_cam_positions), axis=0).max()
            assert spread_m > 0.03
    finally:
        env.close()


# ------------------------------------------------------------------------------------------- collection
def test_collect_with_two_cameras_writes_per_camera_features(tmp_path):
    from spatialvla.lerobot_io import LeRobotDataset
    from spatialvla.sim.collect import main

    out = tmp_path / "mv"
    argv = ["--tasks", "reach", "--episodes", "1", "--image-size", "32", "--max-steps", "120"]
    argv += ["--cameras", "corner4", "gripperPOV", "--crop", "0.14,0.28,0.68,0.68", "none", "--out", str(out)]
    assert main(argv) == 0
    ds = LeRobotDataset(out)
    feats = ds.features
    for cam in ("corner4", "gripperPOV"):
        assert feats[f"observation.images.{cam}"]["dtype"] == "video"
        assert feats[f"observation.images.{cam}"]["shape"] == [32, 32, 3]
        assert feats[f"observation.depth.{cam}"]["shape"] == [32, 32, 1]
        assert feats[f"observation.intrinsic.{cam}"]["shape"] == [9]
        assert feats[f"observation.extrinsic.{cam}"]["shape"] == [16]
    assert ds.depth_keys == ["observation.depth.corner4", "observation.depth.gripperPOV"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [4], "names": list(STATE_NAMES)}
    assert not {"observation.images.image", "observation.depth", "observation.intrinsic"} & set(feats)
    assert ds.num_episodes == 1 and ds.tasks[0] == "Reach a goal position"
    frame = ds.get_frame(0)
    assert frame["observation.images.gripperPOV"].shape == (32, 32, 3)
    assert frame["observation.depth.gripperPOV"].shape == (32, 32)
    assert (frame["observation.depth.gripperPOV"] > 0).all()  # the hand camera looks at the table
    assert frame["observation.intrinsic.corner4"].shape == (3, 3)
    assert frame["observation.intrinsic.corner4"][0, 2] != 16  # the crop moved the principal point
    np.testing.assert_allclose(frame["observation.intrinsic.gripperPOV"][:2, 2], [16, 16])
    state = ds.column("observation.state")
    T_hand = ds.column("observation.extrinsic.gripperPOV").reshape(-1, 4, 4)
    T_corner = ds.column("observation.extrinsic.corner4").reshape(-1, 4, 4)
    offset_m = T_hand[:, :3, 3] - state[:, :3]  # the hand camera rides on the stored hand position
    np.testing.assert_allclose(offset_m, np.broadcast_to(offset_m[0], offset_m.shape), atol=1e-5)
    assert np.ptp(state[:, :3], axis=0).max() > 0.02
    np.testing.assert_array_equal(T_corner, np.broadcast_to(T_corner[0], T_corner.shape))
    summary = json.loads((out / "meta" / "collect.json").read_text())
    assert summary["camera_layout"] == "cameras" and "camera" not in summary
    assert summary["cameras"] == [
        {"name": "corner4", "image_size": 32, "crop": [0.14, 0.28, 0.68, 0.68]},
        {"name": "gripperPOV", "image_size": 32, "crop": None},
    ]


def test_single_camera_collection_keeps_its_names_with_the_robot_state(tmp_path):
    from spatialvla.lerobot_io import LeRobotDataset
    from spatialvla.sim.collect import collect

    out = tmp_path / "one"
    summary = collect(["reach"], 1, out, image_size=16, max_steps=120, progress=False, depth_storage="uint16")
    ds = LeRobotDataset(out)
    assert set(ds.features) - {"timestamp", "frame_index", "episode_index", "index", "task_index"} == {
        "observation.images.image",
        "observation.depth",
        "observation.intrinsic",
        "observation.state",
        "action",
    }
    assert ds.features["observation.state"]["shape"] == [4]
    assert summary["camera"] == "corner4" and summary["crop"] is None and summary["camera_layout"] == "single"
    assert summary["cameras"] == [{"name": "corner4", "image_size": 16, "crop": None}]


def test_collect_refuses_bad_camera_arguments_before_touching_the_output(tmp_path):
    from spatialvla.sim.collect import build_parser, camera_specs, collect

    out = tmp_path / "keep"
    out.mkdir()
    (out / "marker").write_text("x")
    with pytest.raises(ValueError, match=re.escape("unknown camera(s) ['wrist'] for reach; this model has")):
        collect(["reach"], 1, out, cameras=["corner4", "wrist"], progress=False, overwrite=True)
    with pytest.raises(ValueError, match="not both"):
        collect(["reach"], 1, out, camera="corner4", cameras=["corner4"], progress=False, overwrite=True)
    assert (out / "marker").exists()
    with pytest.raises(ValueError, match=re.escape("one per camera (2)")):
        camera_specs(None, ["corner4", "gripperPOV"], 32, [None, None, None])
    specs, layout = camera_specs(None, ["corner4", "gripperPOV"], 32, [(0.1, 0.1, 0.8, 0.8)])
    assert layout == "cameras" and [s.crop for s in specs] == [(0.1, 0.1, 0.8, 0.8)] * 2
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--tasks", "reach", "--out", "x", "--crop", "0.1,0.2"])


def test_collect_blocks_keep_the_demos_a_one_by_one_loop_keeps():
    """The block-wise collection keeps the first N successful configurations in order, with the failures
    before the last kept one dropped, whatever the block size and however many blocks it needs (the
    rollouts here are a fixed success pattern; the simulator's own rollouts are covered above)."""
    from spatialvla.sim import collect as collect_mod

    fails = {1, 2, 5, 9, 10, 11, 17}

    def run_blocks(_fn, blocks):  # ordered, as Pool.imap / map: one result list per block
        for b in blocks:
            yield [
                (i, None if i in fails else {"action": np.zeros((i + 1, 7))})
                for i in range(b["first"], b["stop"])
            ]

    for block in (1, 3, 8):
        collect_mod.BLOCK_CONFIGURATIONS = block
        written: list[int] = []

        def write(frames, out=written):
            out.append(len(frames["action"]) - 1)

        summary = collect_mod._collect_task({"episodes": 10, "attempts": 40}, run_blocks, write)
        want = [i for i in range(40) if i not in fails][:10]
        assert written == want
        assert summary["dropped_config_indices"] == sorted(i for i in fails if i < want[-1])
        assert summary["episodes"] == 10 and summary["frames"] == sum(i + 1 for i in want)
    collect_mod.BLOCK_CONFIGURATIONS = 8
    short = collect_mod._collect_task({"episodes": 10, "attempts": 12}, run_blocks, lambda f: None)
    assert short["episodes"] == 12 - len([i for i in fails if i < 12])
