"""Depth plausibility: one check (``inputs_spatialvla.check_depth_plausible``) wherever depth enters.

A depth map whose median over its valid pixels (finite, > 0) lies outside 1 cm .. 20 m is almost always in
another unit than declared. The three common forms are each refused with the likely mistake named: metres
cast to uint16 millimetres (values 0-2 mm), float millimetres given as metres (400-900 "m"), metres given
with ``depth_unit="mm"`` (0.4-0.9 mm). The cases run through the check itself (analytic medians), the
processor, the dataset reader and training dataset, and a real server over a loopback socket.
``spatialvla-dataset convert`` / ``info`` are covered in tests/test_dataset_cli.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from spatialvla.action_tokenizer import SpatialActionTokenizer
from spatialvla.inputs_spatialvla import (
    DEPTH_MEDIAN_SAMPLES,
    PLAUSIBLE_DEPTH_MEDIAN_M,
    check_depth_plausible,
    depth_median,
)
from spatialvla.tiny_tokenizer import TINY_BINS as BINS
from spatialvla.tiny_tokenizer import TINY_STATISTICS as STATS
from spatialvla.tiny_tokenizer import build_tiny_processor

RNG = np.random.default_rng(0)
METRES = RNG.uniform(0.4, 0.9, (48, 64)).astype(np.float32)  # a tabletop scene, median ~0.65 m
IMAGE = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)

#: the three unit mistakes: (depth as given, declared unit, words of the message)
UNIT_MISTAKES = {
    "metres_cast_to_uint16_mm": (
        (METRES * 3).astype(np.uint16),
        "mm",
        "metres stored as integer millimetres",
    ),
    "float_millimetres_as_metres": (METRES * 1000, "m", "millimetres given as metres"),
    "metres_as_millimetres": (METRES, "mm", "metres given as millimetres"),
}


@pytest.fixture(scope="module")
def processor():
    return build_tiny_processor(SpatialActionTokenizer.uniform(BINS), STATS)


# ---------------------------------------------------------------------------------------------- the check
@pytest.mark.parametrize("case", sorted(UNIT_MISTAKES))
def test_each_unit_mistake_is_refused_naming_it(case):
    depth, unit, words = UNIT_MISTAKES[case]
    with pytest.raises(ValueError) as err:
        check_depth_plausible(depth, declared_unit=unit, name="depth[0]")
    text = str(err.value)
    assert text.startswith("depth[0]: median valid depth") and words in text, text
    assert "allow_implausible_depth=True" in text  # the opt-out is named
    # the opt-out accepts it and returns the median in metres
    median = check_depth_plausible(depth, declared_unit=unit, allow_implausible=True)
    scale = {"m": 1.0, "mm": 1e-3}[unit]
    assert median == pytest.approx(float(np.median(depth[depth > 0].astype(np.float64))) * scale)


def test_plausible_range_edges_and_what_counts_as_valid():
    lo, hi = PLAUSIBLE_DEPTH_MEDIAN_M
    for median in (lo, 1.0, hi):  # the documented range is closed
        assert check_depth_plausible(np.full((8, 8), median, np.float32)) == pytest.approx(median)
    for median in (lo * 0.99, hi * 1.01):
        with pytest.raises(ValueError, match="outside the plausible 0.01 m to 20 m"):
            check_depth_plausible(np.full((8, 8), median, np.float32))
    # invalid pixels (0, NaN, inf, negative) do not count: 90 % holes around a 1 m object is plausible
    d = np.zeros((20, 20), np.float32)
    d[:2] = 1.0
    d[5, :4] = [np.nan, np.inf, -3.0, 0.0]
    assert check_depth_plausible(d) == 1.0
    # no valid pixel: an empty map, not an error (NaN median)
    assert np.isnan(check_depth_plausible(np.zeros((4, 4), np.uint16), declared_unit="mm"))
    with pytest.raises(ValueError, match=r"declared_unit must be one of \['m', 'mm'\]"):
        check_depth_plausible(d, declared_unit="cm")


def test_median_of_a_large_stack_uses_a_bounded_even_subsample():
    """(200, 480, 640) depth: the subsample holds at most ~DEPTH_MEDIAN_SAMPLES pixels and its median is the
    analytic one of a linear ramp (the ramp's median is its middle value)."""
    ramp = np.linspace(0.5, 2.5, 480 * 640, dtype=np.float32).reshape(480, 640)  # median 1.5 m
    stack = np.broadcast_to(ramp, (200, 480, 640))
    summary = depth_median(stack)
    assert summary["median_m"] == pytest.approx(1.5, abs=0.02)
    assert summary["min_m"] >= 0.5 and summary["max_m"] <= 2.5 and summary["valid_fraction"] == 1.0
    from spatialvla.inputs_spatialvla import _depth_subsample

    assert _depth_subsample(stack).size <= 1.1 * DEPTH_MEDIAN_SAMPLES
    assert _depth_subsample(ramp[:200, :300]).size == 200 * 300  # small maps: every pixel


def _scene_m(median_m: float, spread: float, hw: tuple[int, int] = (47, 63)) -> np.ndarray:
    """(H, W) float32 metres spread log-uniformly over ``median_m / spread .. median_m * spread`` (shuffled).
    H * W is odd, so the median is exactly ``median_m`` (the middle of a symmetric log grid)."""
    log_ratio = np.linspace(-np.log(spread), np.log(spread), hw[0] * hw[1])
    depth_m = (median_m * np.exp(log_ratio)).astype(np.float32)
    return np.random.default_rng(0).permutation(depth_m).reshape(hw)


@pytest.mark.parametrize("median_m", [0.01, 0.02, 0.048])
def test_hand_camera_at_contact_passes_in_either_unit(median_m):
    """A wrist / hand camera pressed on a surface (MetaWorld's gripperPOV on a button: 4.8 cm) sees a median
    of a few centimetres: plausible as float metres and as uint16 millimetres."""
    depth_m = _scene_m(median_m, 1.5)
    assert check_depth_plausible(depth_m) == pytest.approx(median_m, rel=1e-6)
    depth_mm = np.round(depth_m * 1000).astype(np.uint16)
    assert check_depth_plausible(depth_mm, declared_unit="mm") == pytest.approx(median_m, abs=1e-3)


@settings(max_examples=60, deadline=None)
@given(median_m=st.floats(0.3, 9.99), spread=st.floats(4.0, 8.0))
def test_unit_mistakes_of_scenes_from_30_cm_to_10_m_are_refused(median_m, spread):
    """Each of the three unit mistakes of a scene whose median lies in 0.3 .. 10 m is refused, naming it:
    metres read as millimetres put the median below 1 cm (10 m / 1000), millimetres read as metres above
    20 m. The scene reaches past 1 m (``spread >= 4``), so metres cast to uint16 keep valid pixels."""
    depth_m = _scene_m(median_m, spread)
    assert check_depth_plausible(depth_m) == pytest.approx(median_m, rel=1e-6)  # the scene itself passes
    mistakes = {
        "metres stored as integer millimetres": (depth_m.astype(np.uint16), "mm"),
        "metres given as millimetres": (depth_m, "mm"),
        "millimetres given as metres": (depth_m * 1000, "m"),
    }
    for words, (depth, unit) in mistakes.items():
        with pytest.raises(ValueError, match=words):
            check_depth_plausible(depth, declared_unit=unit)


def test_a_10_m_scene_read_as_millimetres_lands_on_the_closed_floor():
    """The range is closed: a scene of median exactly 10 m given with ``depth_unit="mm"`` has a median of
    exactly 1 cm and passes (scenes nearer than 10 m are refused, above)."""
    lo, _ = PLAUSIBLE_DEPTH_MEDIAN_M
    assert lo == 0.01
    assert check_depth_plausible(_scene_m(10.0, 4.0), declared_unit="mm") == pytest.approx(lo)


# ---------------------------------------------------------------------------------------------- processor
@pytest.mark.parametrize("case", sorted(UNIT_MISTAKES))
def test_processor_refuses_each_unit_mistake(processor, case):
    depth, unit, words = UNIT_MISTAKES[case]
    with pytest.raises(ValueError, match=words):
        processor(images=[IMAGE], text=["put the cube"], depth=[depth], depth_unit=unit)
    out = processor(
        images=[IMAGE], text=["put the cube"], depth=[depth], depth_unit=unit, allow_implausible_depth=True
    )
    assert out["depth"].shape == (1, 1, processor.image_size, processor.image_size)


def test_processor_check_does_not_change_valid_depth(processor):
    """For a plausible map the check only reads: the output is bit-identical with and without the opt-out,
    and a second map in the batch is checked on its own (the error names depth[1])."""
    kw = dict(images=[IMAGE, IMAGE], text=["a", "b"], depth=[METRES, METRES * 2])
    ref = processor(**kw)["depth"]
    assert torch.equal(processor(**kw, allow_implausible_depth=True)["depth"], ref)
    with pytest.raises(ValueError, match=r"^depth\[1\]: median valid depth 645"):
        processor(images=[IMAGE, IMAGE], text=["a", "b"], depth=[METRES, METRES * 1000])
    with pytest.raises(TypeError, match="allow_implausible_depth must be True or False"):
        processor(**kw, allow_implausible_depth="yes")
    # the option given in common_kwargs is the processor's (not a library error)
    with pytest.raises(ValueError, match="metres given as millimetres"):
        processor(**kw, common_kwargs={"depth_unit": "mm"})


# ---------------------------------------------------------------------------------------------- datasets
def _uint16_dataset(root, depth_mm: np.ndarray):
    """A 2-episode LeRobot dataset whose depth column holds ``depth_mm`` (uint16) in every frame."""
    from spatialvla.lerobot_io import LeRobotWriter

    h, w = depth_mm.shape
    features = {
        "observation.images.image": {"dtype": "video", "shape": [h, w, 3], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "observation.depth": {"dtype": "uint16", "shape": [h, w], "names": ["height", "width"]},
    }
    writer = LeRobotWriter(root, 10, features, depth_storage="uint16")
    for _ in range(2):
        writer.add_episode(
            {
                "observation.images.image": np.zeros((3, h, w, 3), np.uint8),
                "action": np.zeros((3, 7), np.float32),
                "observation.depth": np.broadcast_to(depth_mm, (3, h, w)),
            },
            "pick up the block",
        )
    return writer.finalize()


def test_reader_and_training_dataset_refuse_metres_stored_as_millimetres(tmp_path):
    from spatialvla.lerobot_io import LeRobotDataset
    from spatialvla.train.data import SpatialVLAFrameDataset

    bad = _uint16_dataset(tmp_path / "bad", (METRES * 3).astype(np.uint16))  # metres cast: 1-2 "mm"
    ds = LeRobotDataset(bad)
    with pytest.raises(
        ValueError, match=r"depth feature 'observation.depth' of the dataset .*bad.*metres stored"
    ):
        ds.check_depth("observation.depth")
    with pytest.raises(ValueError, match="--allow_implausible_depth True"):
        SpatialVLAFrameDataset(bad, depth_key="observation.depth")
    frames = SpatialVLAFrameDataset(bad, depth_key="observation.depth", allow_implausible_depth=True)
    assert frames[0]["depth_m"].max() <= 0.002  # read as stored: the opt-out changes nothing
    good = _uint16_dataset(tmp_path / "good", np.round(METRES * 1000).astype(np.uint16))
    median = LeRobotDataset(good).check_depth("observation.depth")
    assert median == pytest.approx(np.median(np.round(METRES * 1000)) / 1000)
    SpatialVLAFrameDataset(good, depth_key="observation.depth")  # plausible: accepted


# ---------------------------------------------------------------------------------------------- server
def test_server_replies_with_the_unit_error_and_keeps_serving(tmp_path):
    pytest.importorskip("websockets", reason="the [serve] extra is not installed")
    pytest.importorskip("msgpack", reason="the [serve] extra is not installed")
    from spatialvla.examples.random_model_demo import build_and_save
    from spatialvla.serve.client import PolicyClient, ServerError
    from spatialvla.serve.engine import PolicyEngine
    from spatialvla.serve.protocol import make_observation
    from spatialvla.serve.server import PolicyServer

    engine = PolicyEngine.from_checkpoint(build_and_save(tmp_path / "tiny"))
    with PolicyServer(engine, port=0, max_batch=2, max_wait_ms=10).start_in_thread() as running:
        with PolicyClient(running.url, timeout=60) as client:
            with pytest.raises(ServerError, match="millimetres given as metres") as err:
                client.infer(make_observation(IMAGE, "put the cube", METRES * 1000))
            assert "allow_implausible_depth" in str(err.value)
            good = client.infer(make_observation(IMAGE, "put the cube", METRES))
            assert np.isfinite(good["actions"]).all()


# ---------------------------------------------------------------------------------------------- collect
def test_collected_depth_is_checked_per_episode(monkeypatch):
    """``spatialvla-collect``'s rollout: the simulator's real depth passes; a renderer that returned
    kilometres (metres / 1000; injected below the renderer) is refused naming the task and configuration."""
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from spatialvla.sim.collect import rollout_expert
    from spatialvla.sim.metaworld_env import CameraSpec, MetaWorldEnv

    env = MetaWorldEnv("reach", 0, "train", CameraSpec("corner4", 32), max_episode_steps=10)
    frames, _ = rollout_expert(env, 0, 3)
    median = check_depth_plausible(frames["observation.depth"], declared_unit="mm")
    assert 0.3 < median < 3.0  # a table-top scene
    render = env.renderer.render
    monkeypatch.setattr(env.renderer, "render", lambda data: (lambda rgb, d: (rgb, d / 1000))(*render(data)))
    with pytest.raises(
        ValueError, match=r"^reach: simulator depth of configuration 0 \(camera 'corner4'\): median"
    ):
        rollout_expert(env, 0, 3)
    env.close()
