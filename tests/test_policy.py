"""Closed-loop policy: chunk queue and temporal ensembling on a real tiny model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spatialvla.examples import random_model_demo as demo
from spatialvla.policy import SpatialVLAPolicy, ensemble_actions

IMAGE = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
DEPTH_M = np.full((120, 160), 1.5, np.float32)
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]], np.float32)


@pytest.fixture(scope="module")
def model_and_processor():
    from spatialvla import SpatialActionTokenizer, SpatialVLAConfig, SpatialVLAForConditionalGeneration
    from spatialvla.tiny_tokenizer import build_tiny_processor

    grids = SpatialActionTokenizer.from_gaussians(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
    processor = build_tiny_processor(grids, demo.DEMO_STATISTICS, words=demo.DEMO_WORDS)
    config = SpatialVLAConfig.tiny(
        use_vision_zoe=False,
        base_vocab_size=len(processor.tokenizer) - grids.vocab_size,
        action_slot_sizes=tuple(b - a for a, b in grids.slot_ranges),
    )
    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(config).eval()
    with torch.no_grad():  # spread the random logits so greedy choices vary across steps
        model.language_model.lm_head.weight.normal_(0.0, 0.5)
    return model, processor


def _step(policy, t):
    # a different image every step, so each chunk differs
    image = np.roll(IMAGE, 7 * t, axis=1)
    return policy.select_action(image, "put the red cube on the plate", depth=DEPTH_M, intrinsic=K), image


def test_ensemble_weights_analytic():
    a, b = np.array([0.0] * 6 + [1.0]), np.array([3.0] * 6 + [0.0])
    out = ensemble_actions([a, b], decay=math.log(2.0))  # ages 1, 0 -> weights 1/2, 1
    np.testing.assert_allclose(out[:6], (0.5 * a[:6] + b[:6]) / 1.5, rtol=1e-12)
    assert out[6] == 0.0  # gripper mean 1/3 -> closed
    np.testing.assert_allclose(ensemble_actions([b, b, b], decay=0.8), b)
    assert ensemble_actions([b, a], decay=0.0)[6] == 1.0  # equal weights: mean 0.5 -> open
    with pytest.raises(ValueError, match=">= 0"):
        ensemble_actions([a], decay=-0.8)


def test_chunk_queue_executes_each_chunk_in_order(model_and_processor):
    model, processor = model_and_processor
    policy = SpatialVLAPolicy(model, processor, unnorm_key="demo_robot")
    T = processor.action_chunk_size
    for episode_step in range(2 * T):
        action, image = _step(policy, episode_step)
        if episode_step % T == 0:  # a fresh chunk is predicted from this step's observation
            chunk = policy.predict_chunk(image, "put the red cube on the plate", DEPTH_M, K)
        np.testing.assert_array_equal(action, chunk[episode_step % T])
    policy.reset()
    assert not policy._queue


def test_temporal_ensemble_matches_manual_mean(model_and_processor):
    model, processor = model_and_processor
    T = processor.action_chunk_size
    policy = SpatialVLAPolicy(model, processor, unnorm_key="demo_robot", ensemble_decay=0.8)
    chunks = []
    for t in range(T + 2):
        action, image = _step(policy, t)
        chunks.append(policy.predict_chunk(image, "put the red cube on the plate", DEPTH_M, K))
        recent = chunks[-T:]  # chunks predicted at t-T+1 .. t
        current = [c[len(recent) - 1 - i] for i, c in enumerate(recent)]
        np.testing.assert_allclose(action, ensemble_actions(current, 0.8), rtol=0, atol=1e-12)
    assert len(set(map(tuple, (c[0] for c in chunks)))) > 1  # the chunks really differ


def test_negative_decay_is_rejected(model_and_processor):
    with pytest.raises(ValueError, match="ensemble_decay"):
        SpatialVLAPolicy(*model_and_processor, ensemble_decay=-0.8)


@pytest.fixture(scope="module")
def two_key_processor(model_and_processor):
    """The demo processor with a second robot whose statistics scale the actions differently."""
    from spatialvla import SpatialActionTokenizer
    from spatialvla.tiny_tokenizer import build_tiny_processor

    grids = SpatialActionTokenizer.from_gaussians(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
    other = {"action": {"q01": [-2.0] * 7, "q99": [4.0] * 7, "mask": [True] * 6 + [False]}}
    stats = {**demo.DEMO_STATISTICS, "robot_b": other}
    return build_tiny_processor(grids, stats, words=demo.DEMO_WORDS)


def test_policy_with_two_statistics_keys(model_and_processor, two_key_processor):
    model, _ = model_and_processor
    proc = two_key_processor
    assert len(proc.unnorm_keys) == 2
    chunks = {}
    for key in proc.unnorm_keys:
        policy = SpatialVLAPolicy(model, proc, unnorm_key=key)
        action, image = _step(policy, 0)
        chunks[key] = policy.predict_chunk(image, "put the red cube on the plate", DEPTH_M, K)
        np.testing.assert_array_equal(action, chunks[key][0])
    # same tokens, different un-normalisation: robot_b maps a_n in [-1, 1] to [-2, 4] on the 6 masked dims
    a, b = chunks["demo_robot"], chunks["robot_b"]
    stats = proc.statistics["demo_robot"]["action"]
    q01, q99 = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    norm = 2 * (a[:, :6] - q01[:6]) / (q99[:6] - q01[:6]) - 1
    np.testing.assert_allclose(b[:, :6], 0.5 * (norm + 1) * 6.0 - 2.0, atol=1e-5)
    np.testing.assert_array_equal(a[:, 6], b[:, 6])


def test_policy_key_errors_are_raised_at_construction(model_and_processor, two_key_processor):
    model, _ = model_and_processor
    with pytest.raises(ValueError, match=r"several statistics.*unnorm_key=.*demo_robot.*robot_b"):
        SpatialVLAPolicy(model, two_key_processor)
    with pytest.raises(
        ValueError, match=r"unknown unnorm_key 'robot_c'; valid keys: \['demo_robot', 'robot_b'\]"
    ):
        SpatialVLAPolicy(model, two_key_processor, unnorm_key="robot_c")


def test_every_keyword_typo_raises(model_and_processor):
    model, processor = model_and_processor
    with pytest.raises(TypeError, match="unorm_key"):
        SpatialVLAPolicy(model, processor, unorm_key="demo_robot")
    policy = SpatialVLAPolicy(model, processor, unnorm_key="demo_robot")
    for method in (policy.select_action, policy.predict_chunk):
        with pytest.raises(TypeError, match="depht"):
            method(IMAGE, "put the red cube on the plate", depht=DEPTH_M)
    with pytest.raises(TypeError, match=r"accepted: \[.*'depth'"):
        processor(images=[IMAGE], text=["put"], depht=[DEPTH_M])
    inputs = processor(images=[IMAGE], text=["put"], depth=[DEPTH_M], intrinsic=K[None])
    with pytest.raises(TypeError, match=r"'temperature'.*accepted"):
        model.predict_action(**inputs, processor=processor, temperature=0.7)
