"""Several cameras and a robot state over spatialvla-serve: the wire layout (``observation/images/<camera>``,
``observation/depths/<camera>``, ``observation/intrinsics/<camera>``, ``observation/extrinsics/<camera>``,
``observation/state``), the metadata that announces it, the errors for requests that do not fit the model,
and chunks through the real ``openpi-client`` equal to an in-process ``SpatialVLAPolicy``.

The server is a real :class:`~spatialvla.serve.server.PolicyServer` on loopback (a thread of this process)
serving a tiny random two-camera model with a 4-d state; the references come from ``SpatialVLAPolicy`` on
the same model and the same observation dicts.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("websockets", reason="the [serve] extra is not installed")
pytest.importorskip("msgpack", reason="the [serve] extra is not installed")

from websockets.exceptions import ConnectionClosed  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from spatialvla.observations import processor_inputs  # noqa: E402
from spatialvla.serve import codec  # noqa: E402
from spatialvla.serve.client import PolicyClient, RemotePolicy  # noqa: E402
from spatialvla.serve.protocol import (  # noqa: E402
    ObservationKeys,
    RequestLayout,
    make_camera_observation,
    make_observation,
    request_from_observation,
)

API_KEY = "multiview-secret"
CAMERAS = ("corner", "wrist")
STATE_DIM = 4
RNG = np.random.default_rng(35)
#: images of the two cameras at different sizes (each camera its own K)
SIZES_HW = {"corner": (96, 128), "wrist": (64, 64), "top": (48, 64)}
BASE_IMAGES = {c: (RNG.random((*hw, 3)) * 255).astype(np.uint8) for c, hw in SIZES_HW.items()}
PROMPTS = ("open the drawer", "put the red cube on the plate", "pick up the blue block")


def _K(hw: tuple[int, int]) -> np.ndarray:
    """(3, 3) float32 pinhole intrinsics of an image of size ``hw`` (principal point at the centre)."""
    h, w = hw
    return np.array([[1.2 * w, 0.0, w / 2], [0.0, 1.2 * w, h / 2], [0.0, 0.0, 1.0]], np.float32)


def _T_robot_from_cam(yaw_rad: float, t_m: tuple[float, float, float]) -> np.ndarray:
    """(4, 4) float32 rigid transform: a rotation about z by ``yaw_rad`` and a translation ``t_m`` metres."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t_m
    return T


def _camera(name: str, i: int, extrinsic: bool) -> dict:
    """Camera ``name`` of observation ``i``: a shifted image, a depth ramp (metres), K and (``extrinsic``)
    T_robot_from_cam."""
    h, w = SIZES_HW[name]
    image = np.ascontiguousarray(np.roll(BASE_IMAGES[name], 7 * i, axis=1))
    depth_m = np.linspace(0.4, 1.5 + 0.1 * i, h * w, dtype=np.float32).reshape(h, w)
    cam = {"image": image, "depth_m": depth_m, "intrinsic": _K((h, w))}
    if extrinsic:
        cam["extrinsic"] = _T_robot_from_cam(0.3 * (len(name) % 3), (0.1 * i, 0.6, 0.4))
    return cam


def _observation(i: int, cameras=CAMERAS + ("top",), extrinsic: bool = True) -> dict:
    """Observation dict ``i`` of ``spatialvla.observations``: named cameras (one more than the model has,
    as a robot with an extra camera sends), the first camera also in the single-camera keys, a 4-d state."""
    cams = {c: _camera(c, i, extrinsic) for c in cameras}
    first = cams[cameras[0]]
    state = np.array([0.05 * i - 0.1, 0.6, 0.15 + 0.02 * i, 0.2 * (i % 4)], np.float32)
    return {
        "instruction": PROMPTS[i % 3],
        "image": first["image"],
        "depth_m": first["depth_m"],
        "intrinsic": first["intrinsic"],
        "cameras": cams,
        "state": state,
    }


# ---------------------------------------------------------------------------------------------- protocol
def test_openpi_msgpack_carries_the_per_camera_keys_unchanged():
    """The per-camera layout is flat string keys of plain arrays: openpi's own packer writes the same bytes
    as ours, and each side reads back exactly the keys and arrays the other wrote."""
    msgpack_numpy = pytest.importorskip(
        "openpi_client.msgpack_numpy", reason="openpi-client is not installed"
    )
    obs = _observation(1)
    request = make_camera_observation(
        {c: obs["cameras"][c] for c in CAMERAS}, obs["instruction"], "demo_robot", state=obs["state"]
    )
    assert sorted(request) == sorted(
        [
            f"observation/{kind}/{c}"
            for kind in ("images", "depths", "intrinsics", "extrinsics")
            for c in CAMERAS
        ]
        + ["observation/state", "prompt", "unnorm_key"]
    )
    ours = codec.packb(request)
    assert msgpack_numpy.Packer().pack(request) == ours == msgpack_numpy.packb(request)
    for back in (codec.unpackb(msgpack_numpy.packb(request)), msgpack_numpy.unpackb(ours)):
        assert sorted(back) == sorted(request)
        for key, value in request.items():
            if isinstance(value, np.ndarray):
                assert back[key].dtype == value.dtype and np.array_equal(back[key], value), key
            else:
                assert back[key] == value
    assert request["observation/state"].dtype == np.float32 and request["observation/state"].shape == (4,)
    assert request["observation/extrinsics/wrist"].dtype == np.float32


def test_request_from_observation_sends_what_the_layout_asks_for():
    obs = _observation(2)
    keys = ObservationKeys()
    # a single-camera model without state (the released layout): the single-camera keys only, from the
    # observation's one camera (as observations.processor_inputs takes it), or its single-camera keys
    one_camera = {**obs, "cameras": {"corner": obs["cameras"]["corner"]}}
    single = request_from_observation(one_camera, RequestLayout(), "demo_robot")
    assert single == request_from_observation(
        {k: v for k, v in obs.items() if k != "cameras"}, RequestLayout(), "demo_robot"
    )
    assert sorted(single) == sorted(
        ["observation/image", "observation/depth", "observation/intrinsic", "prompt", "unnorm_key"]
    )
    assert single["observation/image"] is not None and np.array_equal(
        single["observation/image"], obs["image"]
    )
    assert single.keys() == make_observation(obs["image"], "x", obs["depth_m"], obs["intrinsic"], "k").keys()
    # ... with a state input: plus the state
    with_state = request_from_observation(one_camera, RequestLayout(state_dim=4))
    np.testing.assert_array_equal(with_state["observation/state"], obs["state"])
    # two cameras and a state: the per-camera keys of the model's cameras only (not the robot's third one)
    two = request_from_observation(obs, RequestLayout(cameras=CAMERAS, state_dim=4))
    assert sorted(two) == sorted(
        [keys.camera_key(e, c) for e in ("image", "depth_m", "intrinsic") for c in CAMERAS]
        + ["observation/state", "prompt"]
    )
    np.testing.assert_array_equal(two["observation/images/wrist"], obs["cameras"]["wrist"]["image"])
    # a robot-frame model: the extrinsics too
    robot_frame = request_from_observation(obs, RequestLayout(cameras=CAMERAS, use_extrinsics=True))
    np.testing.assert_array_equal(
        robot_frame["observation/extrinsics/corner"], obs["cameras"]["corner"]["extrinsic"]
    )
    # what the observation lacks is named
    with pytest.raises(
        ValueError, match=r"lacks camera\(s\) \['left'\].*the model takes \['corner', 'left'\]"
    ):
        request_from_observation(obs, RequestLayout(cameras=("corner", "left")))
    with pytest.raises(ValueError, match=r"lacks camera\(s\) \['image'\]"):  # 3 cameras, none the model's
        request_from_observation(obs, RequestLayout())
    with pytest.raises(ValueError, match=r"must have shape \(7,\), got \(4,\)"):
        request_from_observation(obs, RequestLayout(state_dim=7))
    with pytest.raises(ValueError, match="has no 'state'"):
        request_from_observation({**obs, "state": None}, RequestLayout(state_dim=4))
    no_extrinsic = _observation(2, extrinsic=False)
    with pytest.raises(ValueError, match="needs an extrinsic for camera 'corner'"):
        request_from_observation(no_extrinsic, RequestLayout(cameras=CAMERAS, use_extrinsics=True))
    # a server from before several cameras announces none of this: one camera, no state
    assert RequestLayout.from_metadata({"action_chunk_size": 4}) == RequestLayout()
    meta = {"cameras": list(CAMERAS), "state_dim": 4, "use_extrinsics": True, "depth_required": False}
    assert RequestLayout.from_metadata(meta) == RequestLayout(CAMERAS, 4, True, False)


# ---------------------------------------------------------------------------------------------- model
def _build(folder: Path, **variant) -> Path:
    """The tiny random demo model (``random_model_demo.build_and_save``) in a ``variant`` (camera_names,
    state_dim, use_extrinsics), its LM head and state projection spread so that different inputs (states)
    give different chunks."""
    from transformers import AutoModel, AutoProcessor

    from spatialvla.examples import random_model_demo as demo
    from spatialvla.hub import save_hub_folder

    demo.build_and_save(folder / "random", **variant)
    processor = AutoProcessor.from_pretrained(str(folder / "random"), trust_remote_code=True)
    model = AutoModel.from_pretrained(str(folder / "random"), trust_remote_code=True, dtype=torch.float32)
    torch.manual_seed(0)
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.5)
        if model.model.state_projector is not None:  # a state token of the images' magnitude
            model.model.state_projector.weight.normal_(0.0, 1.0)
    return save_hub_folder(model.eval(), processor, folder / "spread", title="tiny multi-view serve test")


def _load(folder: Path):
    """``(model, processor)`` of a checkpoint folder, as the server loads it (trust_remote_code)."""
    from transformers import AutoModel, AutoProcessor

    processor = AutoProcessor.from_pretrained(str(folder), trust_remote_code=True)
    model = AutoModel.from_pretrained(str(folder), trust_remote_code=True, dtype=torch.float32)
    return model.eval(), processor


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny random model with the cameras ``corner`` and ``wrist`` and a 4-d state."""
    return _build(tmp_path_factory.mktemp("multiview"), camera_names=CAMERAS, state_dim=STATE_DIM)


@pytest.fixture(scope="module")
def in_process(checkpoint):
    """``SpatialVLAPolicy`` on its own copy of the model: the reference chunks."""
    from spatialvla.policy import SpatialVLAPolicy

    return SpatialVLAPolicy(*_load(checkpoint), unnorm_key="demo_robot")


@pytest.fixture(scope="module")
def server(checkpoint):
    """A real ``PolicyServer`` on loopback (a thread of this process) serving the model, with an API key."""
    from spatialvla.serve.engine import PolicyEngine
    from spatialvla.serve.server import PolicyServer

    engine = PolicyEngine.from_checkpoint(checkpoint)
    with PolicyServer(
        engine, port=0, api_key=API_KEY, max_batch=4, max_wait_ms=200
    ).start_in_thread() as running:
        yield running


def _model_observation(i: int) -> dict:
    """Observation ``i`` as the camera-frame model takes it in process (no extrinsics)."""
    return _observation(i, extrinsic=False)


def _reference(in_process, observation: dict) -> np.ndarray:
    """The in-process chunk (T, 7) for one observation dict, as the float32 the server replies."""
    return in_process.predict_chunks([observation])[0].astype(np.float32)


def test_metadata_announces_the_cameras_and_the_state(server):
    meta = PolicyClient(server.url, api_key=API_KEY).metadata
    assert meta["cameras"] == list(CAMERAS) and meta["num_views"] == 2
    assert meta["state_dim"] == STATE_DIM and meta["use_extrinsics"] is False
    assert meta["required_keys"] == [
        "observation/images/corner",
        "observation/images/wrist",
        "prompt",
        "observation/intrinsics/corner",
        "observation/intrinsics/wrist",
        "observation/state",
    ]
    assert meta["optional_keys"] == ["observation/depths/corner", "observation/depths/wrist", "unnorm_key"]
    assert meta["observation_keys"]["images"] == "observation/images"
    assert RequestLayout.from_metadata(meta) == RequestLayout(CAMERAS, STATE_DIM, False, False)


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_openpi_client_sends_two_views_and_a_state_and_gets_the_in_process_chunks(server, in_process):
    """The real openpi client, keys written out as a robot script would: the server's chunks equal
    SpatialVLAPolicy's on the same observations, bit for bit; depth is optional per request."""
    pytest.importorskip(
        "openpi_client", reason="openpi-client is not installed (pip install --no-deps openpi-client)"
    )
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy(host=server.url, api_key=API_KEY)
    chunks = []
    for i in range(4):
        obs = _model_observation(i)
        corner, wrist = obs["cameras"]["corner"], obs["cameras"]["wrist"]
        request = {
            "observation/images/wrist": wrist["image"],  # any order: the model sees camera order
            "observation/images/corner": corner["image"],
            "observation/intrinsics/corner": corner["intrinsic"],
            "observation/intrinsics/wrist": wrist["intrinsic"],
            "observation/state": obs["state"],
            "observation/wrist_image": wrist["image"],  # an openpi extra: ignored
            "prompt": obs["instruction"],
        }
        if i % 2:  # with depth: the model's depth estimate is not run
            request["observation/depths/corner"] = corner["depth_m"]
            request["observation/depths/wrist"] = wrist["depth_m"]
        else:
            obs["cameras"] = {
                c: {k: v for k, v in cam.items() if k != "depth_m"} for c, cam in obs["cameras"].items()
            }
        reply = policy.infer(request)
        assert reply["actions"].shape == (4, 7) and reply["actions"].dtype == np.float32
        np.testing.assert_array_equal(reply["actions"], _reference(in_process, obs), err_msg=f"request {i}")
        chunks.append(reply["actions"].tobytes())
    assert len(set(chunks)) > 1  # the inputs really differ
    # the state reaches the model: the server's model inputs hold the request's state, normalised with the
    # key's statistics as in process, and another state gives other inputs
    engine = server.server.engine
    obs = _model_observation(1)
    moved = {**obs, "state": obs["state"] + np.float32([0.2, -0.1, 0.1, 0.5])}
    for o in (obs, moved):
        request = make_camera_observation(
            {c: o["cameras"][c] for c in CAMERAS}, o["instruction"], state=o["state"]
        )
        np.testing.assert_array_equal(policy.infer(request)["actions"], _reference(in_process, o))
        served = engine.encode([engine.parse_request(codec.unpackb(codec.packb(request)))])
        local = in_process.processor(**processor_inputs(in_process.processor, [o]), unnorm_key="demo_robot")
        np.testing.assert_array_equal(served["state"].numpy(), local["state"].numpy())
        for name in ("pixel_values", "intrinsic", "depth"):
            np.testing.assert_array_equal(served[name].numpy(), local[name].numpy(), err_msg=name)
    assert served["pixel_values"].shape[:2] == (1, 2)  # (B, V, 3, S, S): both views
    stats = in_process.processor.statistics["demo_robot"]["state"]
    expected = (
        2
        * (moved["state"] - np.float32(stats["q01"]))
        / (np.float32(stats["q99"]) - np.float32(stats["q01"]))
        - 1
    )
    np.testing.assert_allclose(served["state"].numpy()[0], expected, rtol=0, atol=1e-6)


def test_concurrent_multiview_requests_share_a_model_call_and_get_their_single_answers(server, in_process):
    observations = [_model_observation(i) for i in range(3)]
    clients = [PolicyClient(server.url, api_key=API_KEY, timeout=60) for _ in observations]
    layout = RequestLayout.from_metadata(clients[0].metadata)
    requests = [request_from_observation(o, layout) for o in observations]
    replies: list[dict | None] = [None] * len(requests)
    barrier = threading.Barrier(len(requests))

    def run(i):
        barrier.wait()
        replies[i] = clients[i].infer(requests[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(requests))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert max(r["server_timing"]["batch_size"] for r in replies) > 1
    for obs, reply in zip(observations, replies):
        np.testing.assert_array_equal(reply["actions"], _reference(in_process, obs))
    # the robot-side policy takes the observation dict and sends the cameras and state the server names
    remote = RemotePolicy(clients[0])
    chunk = _reference(in_process, observations[2])
    for t in range(4):
        np.testing.assert_array_equal(remote.select_action(observations[2]), chunk[t])
    assert remote.requests == 1
    remote.close()
    in_process.reset()  # and SpatialVLAPolicy takes the same dict
    for t in range(4):
        np.testing.assert_array_equal(in_process.select_action(observations[2]).astype(np.float32), chunk[t])
    in_process.reset()
    with pytest.raises(ValueError, match="carries its own instruction"):
        in_process.select_action(observations[2], "open the drawer")
    for c in clients[1:]:
        c.close()


def _expect_error(url: str, request: dict) -> str:
    """Send one request on a fresh connection: the server's error text (a text frame, then close 1011)."""
    with connect(
        url, additional_headers={"Authorization": f"Api-Key {API_KEY}"}, max_size=None, open_timeout=30
    ) as ws:
        ws.recv(timeout=30)  # metadata
        ws.send(codec.packb(request))
        reply = ws.recv(timeout=30)
        assert isinstance(reply, str), f"a bad request got a binary reply: {sorted(request)}"
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=30)
        assert info.value.rcvd.code == 1011
        return reply


def _bad_requests() -> list[tuple[str, dict, str]]:
    """(name, request, words of the error) for requests that do not fit the two-camera state model."""
    obs = _model_observation(0)
    no_depth = {**obs, "cameras": {c: {**cam, "depth_m": None} for c, cam in obs["cameras"].items()}}
    good = request_from_observation(no_depth, RequestLayout(CAMERAS, STATE_DIM))
    without = lambda *keys: {k: v for k, v in good.items() if k not in keys}  # noqa: E731
    img = obs["cameras"]["corner"]["image"]
    return [
        ("missing camera", without("observation/images/wrist"),
         "missing camera(s) ['wrist']: send ['observation/images/wrist'] as (H, W, 3) uint8 RGB; this model's "
         "cameras: ['corner', 'wrist']"),
        ("no image", {"prompt": "x", "observation/state": obs["state"]},
         "missing camera(s) ['corner', 'wrist']: send ['observation/images/corner', 'observation/images/wrist']"),
        ("unknown camera", {**good, "observation/images/top": img},
         "unknown camera 'top' in key 'observation/images/top'; this model's cameras: ['corner', 'wrist']"),
        ("unknown camera's depth", {**good, "observation/depths/left": obs["cameras"]["corner"]["depth_m"]},
         "unknown camera 'left'"),
        ("state of the wrong size", {**good, "observation/state": np.zeros(7, np.float32)},
         "'observation/state' must have shape (4,) (this model's state_dim), got (7,)"),
        ("no state", without("observation/state"), "missing key 'observation/state': the robot state, a (4,)"),
        ("state a str", {**good, "observation/state": "up"}, "'observation/state' must be a (4,) float array"),
        ("single-camera keys", {"observation/image": img, "prompt": "x", "observation/state": obs["state"]},
         "this model takes 2 cameras ['corner', 'wrist']: send ['observation/images/corner', "
         "'observation/images/wrist']"),
        ("both forms", {**good, "observation/image": img}, "send either the single-camera keys"),
        ("depth for one camera", {**good, "observation/depths/corner": obs["cameras"]["corner"]["depth_m"]},
         "send 'depth_m' for every camera or for none: given for ['corner'], missing for ['wrist']"),
        ("no intrinsics", without("observation/intrinsics/corner", "observation/intrinsics/wrist"),
         "several cameras ['corner', 'wrist'] needs every camera's intrinsics"),
        ("depth of another size", {**good, "observation/depths/wrist": np.ones((5, 5), np.float32),
                                   "observation/depths/corner": obs["cameras"]["corner"]["depth_m"]},
         "'observation/depths/wrist' must be (H, W) = (64, 64) like the image"),
        ("extrinsics for a camera-frame model", {**good, "observation/extrinsics/corner": np.eye(4, dtype=np.float32)},
         "this model takes no extrinsics (use_extrinsics=False"),
        ("typo", {**without("observation/images/wrist"), "observation/image/wrist": img},
         "did you mean 'observation/images/wrist'?"),
        ("skewed intrinsics (the processor's check)",
         {**good, "observation/intrinsics/wrist": _K(SIZES_HW["wrist"]) + np.float32([[0, 0, 0], [5, 0, 0], [0, 0, 0]])},
         "K[1, 0] must be 0"),
    ]  # fmt: skip


def test_requests_that_do_not_fit_the_model_get_errors_naming_the_choices(server, in_process):
    for name, request, words in _bad_requests():
        text = _expect_error(server.url, request)
        assert text.startswith("invalid request: ") and words in text, (name, text)
    with PolicyClient(server.url, api_key=API_KEY, timeout=60) as c:  # still serving
        obs = _model_observation(2)
        reply = c.infer(request_from_observation(obs, RequestLayout.from_metadata(c.metadata)))
        np.testing.assert_array_equal(reply["actions"], _reference(in_process, obs))


def test_a_single_camera_model_with_a_state_takes_either_key_form(tmp_path):
    """One camera and a state: the single-camera keys plus ``observation/state``, or the per-camera keys of
    its one camera; the same chunk as in process either way. Its metadata lists the flat keys."""
    from spatialvla.policy import SpatialVLAPolicy
    from spatialvla.serve.engine import PolicyEngine
    from spatialvla.serve.protocol import RequestError

    folder = _build(tmp_path, state_dim=STATE_DIM)
    engine = PolicyEngine(*_load(folder))
    local = SpatialVLAPolicy(*_load(folder))
    meta = engine.metadata()
    assert meta["cameras"] == ["image"] and meta["state_dim"] == STATE_DIM
    assert meta["required_keys"] == ["observation/image", "prompt", "observation/state"]
    obs = _observation(3, cameras=("corner",), extrinsic=False)
    flat = make_observation(
        obs["image"], obs["instruction"], obs["depth_m"], obs["intrinsic"], state=obs["state"]
    )
    named = make_camera_observation(
        {"image": obs["cameras"]["corner"]}, obs["instruction"], state=obs["state"]
    )
    assert request_from_observation(obs, RequestLayout.from_metadata(meta)).keys() == flat.keys()
    outcomes = engine.infer_batch([engine.parse_request(r) for r in (flat, named)])
    expected = local.predict_chunks([obs])[0].astype(np.float32)
    for outcome in outcomes:
        assert outcome.error is None and outcome.batch_size == 2
        np.testing.assert_array_equal(outcome.actions, expected)
    with pytest.raises(RequestError, match=r"unknown camera 'corner'.*this model's cameras: \['image'\]"):
        engine.parse_request({**named, "observation/images/corner": obs["image"]})
    with pytest.raises(RequestError, match=r"no extrinsics \(use_extrinsics=False"):
        engine.parse_request({**named, "observation/extrinsics/image": np.eye(4, dtype=np.float32)})
    with pytest.raises(RequestError, match=r"must have shape \(4,\).*got \(2, 2\)"):
        engine.parse_request({**flat, "observation/state": np.zeros((2, 2), np.float32)})


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_metaworld_with_two_cameras_and_the_state_through_the_server_equals_in_process(tmp_path):
    """A robot-frame model of MetaWorld's ``corner4`` and the moving ``gripperPOV`` camera with the 4-d
    robot state: the evaluation through the server (every camera, its extrinsic and the state sent) gives
    the episodes of the in-process evaluation."""
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    from spatialvla.serve.engine import PolicyEngine
    from spatialvla.serve.server import PolicyServer
    from spatialvla.serve.sim_client import ServerBatchPolicy
    from spatialvla.sim.evaluate import evaluate_task
    from spatialvla.sim.metaworld_env import CameraSpec
    from spatialvla.sim.policies import ModelBatchPolicy

    folder = _build(
        tmp_path, camera_names=("corner4", "gripperPOV"), state_dim=STATE_DIM, use_extrinsics=True
    )
    cameras = [CameraSpec(name="corner4", image_size=64), CameraSpec(name="gripperPOV", image_size=48)]
    run = dict(task="window-open", episodes=2, seed=1, num_envs=2, camera=cameras, max_steps=10)
    local_policy = ModelBatchPolicy(*_load(folder), unnorm_key="demo_robot")
    local = evaluate_task(policy=local_policy, **run)
    engine = PolicyEngine.from_checkpoint(folder)
    with PolicyServer(engine, port=0, max_batch=2, max_wait_ms=200).start_in_thread() as running:
        remote_policy = ServerBatchPolicy(running.url)
        assert remote_policy.predictor.layout == RequestLayout(
            ("corner4", "gripperPOV"), STATE_DIM, True, False
        )
        try:
            remote = evaluate_task(policy=remote_policy, **run)
        finally:
            remote_policy.close()
        sizes = running.server.batch_sizes
    print("in-process:", local.returns, " server:", remote.returns, " batch sizes:", dict(sizes))
    assert (remote.success, remote.steps, remote.returns) == (local.success, local.steps, local.returns)
    assert remote_policy.num_model_calls == local_policy.num_model_calls and max(sizes) == 2
