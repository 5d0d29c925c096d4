"""Several cameras and a robot state: geometry, model, processor, Hub round trip, bad inputs.

The released single-camera layout is covered by the parity tests (tests/test_modeling.py, the authors'
fixture); here: a one-view model given the ``(B, 1, ...)`` layout computes the released numbers, the
multi-view geometry against an independent numpy reference, and the multi-view + state path end to end.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_prompt_batch, make_tiny_model

from spatialvla.ego3d import backproject_patches, frequency_encoding, points_to_frame
from spatialvla.observations import processor_inputs

CAMERAS = ("front", "wrist")


def _rotation(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) T_world_from_cam of a camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def _plane_depth(K: np.ndarray, T_world_from_cam: np.ndarray, size: int) -> np.ndarray:
    """(size, size) z-depth of the world plane z = 0 seen by the camera (pixel centres)."""
    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    R, t = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    rays_world = rays_cam @ R.T
    return (-t[2] / rays_world[..., 2]).astype(np.float32)  # the depth d with t_z + d * ray_z = 0


# ------------------------------------------------------------------------------------------------ geometry
def test_points_to_frame_matches_numpy():
    rng = np.random.default_rng(0)
    R = _rotation("z", 0.7) @ _rotation("x", -1.1)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.2, 0.9]
    pts = rng.normal(size=(2, 5, 12)).astype(np.float32)
    got = points_to_frame(torch.from_numpy(pts), torch.from_numpy(np.stack([T, np.eye(4)])).float())
    want0 = (pts[0].reshape(-1, 3) @ R.T + T[:3, 3]).reshape(5, 12)
    np.testing.assert_allclose(got[0].numpy(), want0, atol=1e-5)
    np.testing.assert_allclose(got[1].numpy(), pts[1], atol=1e-6)


def test_point_seen_by_two_cameras_lands_in_one_robot_frame_position():
    """A table point seen by two cameras with known extrinsics back-projects (through the model's own
    back-projection and frame change) to the same robot-frame position from both views, within the depth
    quantisation of uint16 millimetres."""
    size, patch, reso = 224, 14, 14  # one-pixel sub-patches: each point is one pixel's back-projection
    K = np.array([[200.0, 0.0, 112.0], [0.0, 200.0, 112.0], [0.0, 0.0, 1.0]])
    target = np.array([0.05, 0.6, 0.0])
    poses = [_look_at(np.array([0.6, 0.0, 0.7]), target), _look_at(np.array([-0.3, 0.9, 0.4]), target)]
    found = []
    for T in poses:
        depth_mm = np.round(_plane_depth(K, T, size) * 1000).astype(np.uint16)  # a sensor's quantisation
        depth_m = torch.from_numpy(depth_mm.astype(np.float32) / 1000)[None, None]
        pts_cam = backproject_patches(depth_m, torch.from_numpy(K).float(), patch_size=patch, reso=reso)
        pts_robot = points_to_frame(pts_cam, torch.from_numpy(T).float()[None])[0].reshape(-1, 3)
        # the sub-patch whose centre the target projects to
        p_cam = np.linalg.inv(T)[:3] @ np.append(target, 1.0)
        u, v = (K @ p_cam)[:2] / p_cam[2]
        block = patch // reso
        row, col = int(v // block), int(u // block)
        hp = size // patch
        index = ((row // reso) * hp + col // reso) * reso * reso + (row % reso) * reso + col % reso
        sub_centre = np.array([(col + 0.5) * block, (row + 0.5) * block])
        found.append((pts_robot[index].numpy(), sub_centre - [u, v]))
    for point, offset_px in found:
        assert abs(point[2]) < 2e-3  # on the table, within the millimetre quantisation
        assert np.linalg.norm(offset_px) <= 0.71  # the pixel containing the target
        assert np.linalg.norm(point - target) < 6e-3  # within that pixel's footprint (~4 mm here)
    assert np.linalg.norm(found[0][0] - found[1][0]) < 1e-2  # one robot-frame place from both views


def test_default_encoding_is_the_released_one():
    pts = torch.randn(2, 3, 12, generator=torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(
        frequency_encoding(pts, 8).numpy(), frequency_encoding(pts, 8, (0.0, 0.0, 2.0), 2.0).numpy()
    )
    shifted = frequency_encoding(pts + torch.tensor([0.0, 0.6, 0.15]).repeat(4), 8, (0.0, 0.6, 0.15), 2.0)
    np.testing.assert_allclose(
        shifted.numpy(), frequency_encoding(pts, 8, (0.0, 0.0, 0.0), 2.0).numpy(), atol=1e-5
    )


# ------------------------------------------------------------------------------------------------ model
def _multiview_batch(config, b: int, views: int, seed: int = 0):
    size = config.vision_config.image_size
    n = (size // config.vision_config.patch_size) ** 2 * views + (1 if config.state_dim else 0)
    batch = make_prompt_batch(config, [3 + i for i in range(b)], seed=seed)
    # the prompt helper writes 256 <image> ids: rebuild the prefix for V views (+ state)
    rows = []
    for ids, mask in zip(batch["input_ids"], batch["attention_mask"]):
        text = ids[mask.bool()][256:]
        rows.append(torch.cat([torch.full((n,), config.image_token_index), text]))
    width = max(len(r) for r in rows)
    input_ids = torch.zeros(b, width, dtype=torch.long)
    attention = torch.zeros(b, width, dtype=torch.long)
    for i, r in enumerate(rows):
        input_ids[i, width - len(r) :], attention[i, width - len(r) :] = r, 1
    rng = np.random.default_rng(seed)
    T = np.stack([_look_at(np.array([0.5, 0.1 * v, 0.6]), np.array([0.0, 0.6, 0.0])) for v in range(views)])
    return {
        "input_ids": input_ids,
        "attention_mask": attention,
        "pixel_values": torch.from_numpy(rng.random((b, views, 3, size, size), dtype=np.float32)),
        "intrinsic": batch["intrinsic"][:1].expand(b * views, 3, 3).reshape(b, views, 3, 3).clone(),
        "depth": torch.from_numpy(rng.uniform(0.3, 1.5, (b, views, 1, size, size)).astype(np.float32)),
        "extrinsic": torch.from_numpy(np.broadcast_to(T, (b, views, 4, 4)).astype(np.float32).copy()),
        "state": torch.from_numpy(rng.normal(size=(b, config.state_dim)).astype(np.float32)),
    }


def test_one_view_in_the_view_layout_is_the_released_computation():
    model = make_tiny_model(seed=1)
    batch = make_prompt_batch(model.config, [3, 5], seed=2)
    flat = model(**batch).logits
    viewed = model(
        **{**batch, "pixel_values": batch["pixel_values"][:, None], "intrinsic": batch["intrinsic"][:, None],
           "depth": batch["depth"][:, None]}
    ).logits  # fmt: skip
    assert torch.equal(flat, viewed)


@pytest.fixture(scope="module")
def multiview_model():
    return make_tiny_model(
        seed=3,
        num_views=2,
        state_dim=4,
        use_extrinsics=True,
        ego3d_center_m=[0.0, 0.6, 0.15],
        ego3d_scale_m=0.5,
    )


def test_multiview_batched_equals_one_at_a_time(multiview_model):
    batch = _multiview_batch(multiview_model.config, 3, 2)
    whole = multiview_model.predict_action(**batch).action_token_ids
    for i in range(3):
        one = {k: v[i : i + 1] for k, v in batch.items()}
        one["input_ids"] = one["input_ids"][:, one["attention_mask"][0].argmax() :]
        one["attention_mask"] = one["attention_mask"][:, one["attention_mask"][0].argmax() :]
        assert torch.equal(multiview_model.predict_action(**one).action_token_ids, whole[i : i + 1])


def test_state_and_each_view_change_the_prediction_inputs(multiview_model):
    """The state token and both views reach the decoder; a view's own features do not depend on the other
    view's image (views are encoded independently, then fused by the decoder)."""
    batch = _multiview_batch(multiview_model.config, 1, 2)
    base = multiview_model(**batch).logits
    other_state = multiview_model(**{**batch, "state": batch["state"] + 1.0}).logits
    assert not torch.allclose(base, other_state)
    enc = multiview_model.model.encode_images
    feats = enc(
        batch["pixel_values"], batch["intrinsic"], batch["depth"], extrinsic=batch["extrinsic"]
    ).pooler_output
    pixels = batch["pixel_values"].clone()
    pixels[:, 1] = 1.0 - pixels[:, 1]
    changed = enc(pixels, batch["intrinsic"], batch["depth"], extrinsic=batch["extrinsic"]).pooler_output
    n = feats.shape[1] // 2
    assert torch.equal(feats[:, :n], changed[:, :n])
    assert not torch.allclose(feats[:, n:], changed[:, n:])


def test_extrinsic_moves_the_encoding(multiview_model):
    """With use_extrinsics, moving a camera (same image and depth) changes its Ego3D input points by the
    rigid transform."""
    batch = _multiview_batch(multiview_model.config, 1, 2)
    moved = batch["extrinsic"].clone()
    moved[:, 0, :3, 3] += torch.tensor([0.1, 0.0, 0.0])
    a = multiview_model(**batch).logits
    b = multiview_model(**{**batch, "extrinsic": moved}).logits
    assert not torch.allclose(a, b)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda b: {"state": None}, "takes the robot state"),
        (lambda b: {"state": b["state"][:, :3]}, "state must have shape"),
        (lambda b: {"extrinsic": None}, "robot frame"),
        (lambda b: {"pixel_values": b["pixel_values"][:, :1]}, "num_views = 2"),
        (lambda b: {"intrinsic": b["intrinsic"][:, :1]}, "intrinsic must have shape"),
        (lambda b: {"extrinsic": b["extrinsic"] * 2}, "not a rigid T"),
        (lambda b: {"state": b["state"] * float("nan")}, "NaN"),
    ],
)
def test_model_refuses_bad_multiview_inputs(multiview_model, change, message):
    batch = _multiview_batch(multiview_model.config, 2, 2)
    with pytest.raises(ValueError, match=message):
        multiview_model(**{**batch, **change(batch)})


def test_state_and_extrinsic_refused_by_a_model_without_them():
    model = make_tiny_model(seed=1)
    batch = make_prompt_batch(model.config, [3], seed=2)
    with pytest.raises(ValueError, match="takes no robot state"):
        model(**batch, state=torch.zeros(1, 4))
    with pytest.raises(ValueError, match="use_extrinsics=False"):
        model(**batch, extrinsic=torch.eye(4)[None])


# ------------------------------------------------------------------------------------------------ processor
@pytest.fixture(scope="module")
def multiview_folder(tmp_path_factory):
    from spatialvla.examples.random_model_demo import build_and_save

    return build_and_save(
        tmp_path_factory.mktemp("mv") / "policy", camera_names=CAMERAS, state_dim=4, use_extrinsics=True
    )


@pytest.fixture(scope="module")
def loaded(multiview_folder):
    from transformers import AutoModel, AutoProcessor

    processor = AutoProcessor.from_pretrained(multiview_folder, trust_remote_code=True)
    model = AutoModel.from_pretrained(multiview_folder, trust_remote_code=True).eval()
    return model, processor


def _observations(b: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    obs = []
    for i in range(b):
        cams = {
            "front": {
                "image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                "depth_m": rng.uniform(0.5, 1.5, (64, 64)).astype(np.float32),
                "intrinsic": np.array([[60.0, 0, 32], [0, 60, 32], [0, 0, 1]]),
                "extrinsic": _look_at(np.array([0.6, 0.0, 0.6]), np.array([0.0, 0.6, 0.0])),
            },
            "wrist": {
                "image": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
                "depth_m": rng.uniform(0.1, 0.4, (48, 64)).astype(np.float32),
                "intrinsic": np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
                "extrinsic": _look_at(np.array([0.1, 0.5 + 0.05 * i, 0.3]), np.array([0.0, 0.6, 0.0])),
            },
        }
        obs.append({"instruction": "push the puck", "cameras": cams, "state": rng.uniform(0, 1, 4)})
    return obs


def test_processor_layout_and_named_form(loaded):
    model, processor = loaded
    assert processor.camera_names == list(CAMERAS) and processor.state_dim == 4
    assert model.config.num_views == 2 and model.config.state_dim == 4
    obs = _observations(2)
    nested = processor(**processor_inputs(processor, obs, True))
    n = processor.num_image_tokens
    assert (nested["input_ids"] == model.config.image_token_index).sum(1).tolist() == [2 * n + 1] * 2
    assert nested["pixel_values"].shape == (2, 2, 3, 224, 224)
    assert nested["intrinsic"].shape == (2, 2, 3, 3) and nested["extrinsic"].shape == (2, 2, 4, 4)
    assert nested["depth"].shape == (2, 2, 1, 224, 224) and nested["state"].shape == (2, 4)
    # K scaled per view from its own image size
    np.testing.assert_allclose(nested["intrinsic"][0, 1, 1, 1].item(), 50 * 224 / 48, rtol=1e-6)
    reversed_cams = [{**o, "cameras": dict(reversed(list(o["cameras"].items())))} for o in obs]
    named = processor(
        images={c: [o["cameras"][c]["image"] for o in reversed_cams] for c in reversed(CAMERAS)},
        text=[o["instruction"] for o in obs],
        depth={c: [o["cameras"][c]["depth_m"] for o in obs] for c in CAMERAS},
        intrinsic={c: obs[0]["cameras"][c]["intrinsic"] for c in CAMERAS},
        extrinsic={c: [o["cameras"][c]["extrinsic"] for o in obs] for c in CAMERAS},
        state=np.stack([o["state"] for o in obs]),
    )
    for key in nested:
        assert torch.equal(nested[key], named[key]), key
    # the state normalisation: 2 (s - q01) / (q99 - q01) - 1 with the dataset's statistics, not clipped
    st = processor.statistics["demo_robot"]["state"]
    want = 2 * (obs[0]["state"] - np.array(st["q01"])) / (np.array(st["q99"]) - np.array(st["q01"])) - 1
    np.testing.assert_allclose(nested["state"][0].numpy(), want, rtol=1e-6)


def test_loaded_model_predicts_and_batch_equals_single(loaded):
    model, processor = loaded
    obs = _observations(3, seed=1)
    whole = model.predict_action(**processor(**processor_inputs(processor, obs, True)), processor=processor)
    assert whole.actions.shape == (3, processor.action_chunk_size, 7)
    for i in range(3):
        one = model.predict_action(
            **processor(**processor_inputs(processor, obs[i : i + 1], True)), processor=processor
        )
        assert torch.equal(one.action_token_ids, whole.action_token_ids[i : i + 1])


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda k: {"images": [k["images"][0], k["images"][1][:1]]}, "sample 1 has 1 view"),
        (lambda k: {"images": [v[0] for v in k["images"]]}, "takes 2 camera views"),
        (lambda k: {"state": k["state"][:, :3]}, r"state must be \(2, 4\)"),
        (lambda k: {"state": None}, "takes the robot state"),
        (lambda k: {"intrinsic": None}, "intrinsic= is required with several cameras"),
        (lambda k: {"intrinsic": [[np.array([[60.0, 0, 200], [0, 60, 32], [0, 0, 1]]), v[1]] for v in k["intrinsic"]]},
         "sample 0, camera 'front'.*outside its 64 x 64 image"),
        (lambda k: {"extrinsic": [[np.eye(4) * 2, v[1]] for v in k["extrinsic"]]}, "not a rigid T"),
        (lambda k: {"images": {"front": [v[0] for v in k["images"]], "top": [v[1] for v in k["images"]]}},
         r"unknown camera\(s\) \['top'\], missing \['wrist'\]"),
    ],
)  # fmt: skip
def test_processor_refuses_bad_multiview_inputs(loaded, change, message):
    _, processor = loaded
    kwargs = processor_inputs(processor, _observations(2), True)
    kwargs.update(change(kwargs))
    with pytest.raises((ValueError, TypeError), match=message):
        processor(**{k: v for k, v in kwargs.items() if v is not None})


def test_observation_without_a_camera_is_refused(loaded):
    _, processor = loaded
    obs = _observations(1)
    del obs[0]["cameras"]["wrist"]
    with pytest.raises(ValueError, match=r"lacks camera\(s\) \['wrist'\]"):
        processor_inputs(processor, obs, True)


def test_model_and_processor_disagreeing_on_views_are_refused(loaded):
    from spatialvla.checkpoint_spatialvla import check_processor

    model, processor = loaded
    config = type(model.config).from_dict({**model.config.to_dict(), "num_views": 3})
    with pytest.raises(ValueError, match="camera views: processor 2 vs model 3"):
        check_processor(config, processor)


def test_folder_whose_processor_disagrees_on_cameras_fails_at_load(multiview_folder, tmp_path):
    import json
    import shutil

    from transformers import AutoModel

    folder = tmp_path / "edited"
    shutil.copytree(multiview_folder, folder)
    saved = json.loads((folder / "processor_config.json").read_text())
    saved["camera_names"] = ["front"]
    saved["state_dim"] = 2
    (folder / "processor_config.json").write_text(json.dumps(saved))
    with pytest.raises(
        ValueError, match=r"camera views: processor_config.json 1 vs config.json 2[\s\S]*state"
    ):
        AutoModel.from_pretrained(folder, trust_remote_code=True)
