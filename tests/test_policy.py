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
    from spatialvla import SpatialVLAConfig, SpatialVLAForConditionalGeneration
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    grids = gaussian_grids(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
    processor = build_tiny_processor(grids, demo.DEMO_STATISTICS, words=demo.DEMO_WORDS)
    config = SpatialVLAConfig.tiny(
        use_vision_zoe=False,
        base_vocab_size=len(processor.tokenizer) - grids.vocab_size,
        action_slot_sizes=tuple(b - a for a, b in grids.slot_ranges),
    )
    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(config).eval()
    with torch.no_grad():  # spread the random logits so greedy choices vary across steps
        model.lm_head.weight.normal_(0.0, 0.5)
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


def test_policy_refuses_a_processor_from_another_checkpoint(model_and_processor):
    """A processor whose grids give another action-token layout (here: 2 fewer yaw bins, so 32 rotation
    tokens fewer) is refused at construction, naming both sides, instead of decoding with the wrong grids."""
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    model, _ = model_and_processor
    bins = {**demo.DEMO_NUM_BINS, "rotation": {**demo.DEMO_NUM_BINS["rotation"], "yaw_bins": 2}}
    grids = gaussian_grids(demo.DEMO_GAUSSIANS, num_bins=bins)
    other = build_tiny_processor(grids, demo.DEMO_STATISTICS, words=demo.DEMO_WORDS)
    with pytest.raises(ValueError, match="disagree"):
        SpatialVLAPolicy(model, other)


@pytest.fixture(scope="module")
def two_key_processor(model_and_processor):
    """The demo processor with a second robot whose statistics scale the actions differently."""
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    grids = gaussian_grids(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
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


# ---------------------------------------------------------------------------------------------- executor
class _Script:
    """``predict_chunks`` returning scripted chunks in call order: chunk c of a call is ``CHUNKS[n]`` for the
    n-th chunk handed out; records the observations it was given."""

    def __init__(self, T: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.chunks = rng.normal(0.0, 0.01, size=(400, T, 7))
        self.chunks[..., 6] = rng.uniform(0.0, 1.0, size=(400, T))  # grippers either side of 0.5
        self.n, self.seen = 0, []

    def __call__(self, observations):
        out = self.chunks[self.n : self.n + len(observations)]
        self.n += len(observations)
        self.seen.append(list(observations))
        return out.copy()


class _ReferenceBatch:
    """The former per-environment chunk execution (queues of deques, chunk lists, per-index sticky rule),
    kept here verbatim as the reference the vectorised executor must reproduce bit for bit."""

    def __init__(self, predict, T, execution, replan_every, decay, sticky, n):
        from collections import deque

        self.predict, self.T, self.execution, self.decay, self.sticky_n = predict, T, execution, decay, sticky
        k = T if execution == "chunk" else (1 if execution == "ensemble" else replan_every)
        self.k = k if k is not None else max(1, T // 2)
        self.queues = [deque() for _ in range(n)]
        self.chunks = [deque(maxlen=T) for _ in range(n)]
        self.since = [self.k] * n
        self.hold, self.value = [0] * n, [None] * n

    def reset_env(self, i):
        from collections import deque

        self.queues[i], self.chunks[i] = deque(), deque(maxlen=self.T)
        self.since[i], self.hold[i], self.value[i] = self.k, 0, None

    def act(self, observations):
        from collections import deque

        need = [
            i
            for i, o in enumerate(observations)
            if o is not None and (self.execution == "ensemble" or self.since[i] >= self.k)
        ]
        if need:
            for i, chunk in zip(need, self.predict([observations[i] for i in need])):
                if self.execution == "ensemble":
                    self.chunks[i].append(chunk)
                else:
                    self.queues[i] = deque(chunk[: self.k])
                self.since[i] = 0
        out = []
        for i, o in enumerate(observations):
            if o is None:
                out.append(None)
                continue
            if self.execution == "ensemble":
                n = len(self.chunks[i])
                action = _reference_ensemble([c[n - 1 - j] for j, c in enumerate(self.chunks[i])], self.decay)
            else:
                action = self.queues[i].popleft()
            self.since[i] += 1
            action = np.asarray(action, np.float64).copy()
            if self.sticky_n > 0:
                if self.hold[i] > 0:
                    action[6] = self.value[i]
                    self.hold[i] -= 1
                elif self.value[i] is not None and action[6] != self.value[i]:
                    self.hold[i] = self.sticky_n - 1
                self.value[i] = float(action[6])
            out.append(action)
        return out


def _reference_ensemble(predictions, decay):
    """The former ``ensemble_actions`` formula (oldest first, weights exp(-decay * age), 0.5 gripper rule)."""
    stacked = np.stack([np.asarray(p, np.float64) for p in predictions])
    ages = np.arange(len(predictions) - 1, -1, -1, dtype=np.float64)
    weights = np.exp(-decay * ages)
    action = (weights[:, None] * stacked).sum(0) / weights.sum()
    action[6] = float(action[6] >= 0.5)
    return action


MODES = [
    ("chunk", None, 0.8, 0),
    ("receding", 2, 0.8, 0),
    ("receding", 1, 0.8, 3),
    ("ensemble", None, 0.8, 0),
    ("ensemble", None, 0.3, 2),
    ("chunk", None, 0.8, 2),
]


@pytest.mark.parametrize("execution,replan_every,decay,sticky", MODES)
def test_executor_reproduces_the_former_per_environment_code(execution, replan_every, decay, sticky):
    """Three environments ending at different steps, one restarted alone: every action bit-identical."""
    from spatialvla.executor import ChunkExecutor

    T, n = 4, 3
    new_script, old_script = _Script(T), _Script(T)
    ex = ChunkExecutor(
        new_script, T, execution=execution, replan_every=replan_every, ensemble_decay=decay,
        sticky_gripper=sticky, num_envs=n,
    )  # fmt: skip
    ref = _ReferenceBatch(old_script, T, execution, replan_every, decay, sticky, n)
    ends = [9, 13, 6]  # env 2 ends at step 6 and restarts at step 8
    for t in range(14):
        if t == 8:
            ex.reset_envs([2])
            ref.reset_env(2)
        alive = [t < ends[i] or (i == 2 and t >= 8) for i in range(n)]
        obs = [f"obs{i}@{t}" if alive[i] else None for i in range(n)]
        got, want = ex.act(obs), ref.act(obs)
        for i in range(n):
            if want[i] is None:
                assert np.isnan(got[i]).all()
            else:
                np.testing.assert_array_equal(got[i], want[i], err_msg=f"{execution} step {t} env {i}")
    assert new_script.seen == old_script.seen  # the same observations asked for, in the same batches
    assert ex.num_calls == len(new_script.seen) and ex.batch_sizes == [len(s) for s in new_script.seen]


def test_executor_prefetch_for_a_batch_keeps_every_action_on_its_step():
    from spatialvla.executor import ChunkExecutor

    T = 4
    script = _Script(T)
    ex = ChunkExecutor(script, T, prefetch=True, prefetch_at=1, num_envs=2)
    try:
        for t in range(11):
            obs = [f"a{t}", f"b{t}" if t < 7 else None]
            actions = ex.act(obs)
            for i in range(2 if t < 7 else 1):
                r, k = ex.last_origin[i]
                assert r + k == t  # entry k of the chunk predicted at step r is this step's action
                call = [c for c, seen in enumerate(script.seen) if obs[i].replace(str(t), str(r)) in seen][0]
                row = sum(len(s) for s in script.seen[:call]) + script.seen[call].index(f"{'ab'[i]}{r}")
                np.testing.assert_array_equal(actions[i], script.chunks[row][k])
            assert np.isnan(actions[1]).all() == (t >= 7)
    finally:
        ex.close()  # cancels the request of step 10 if it has not started yet
    # one blocking call at step 0, then prefetched at steps 2, 4, 6 (both envs in one call), 8 (and 10)
    assert script.seen[:5] == [["a0", "b0"], ["a2", "b2"], ["a4", "b4"], ["a6", "b6"], ["a8"]]
    assert script.seen[5:] in ([], [["a10"]])


def test_executor_refuses_bad_settings_and_bad_chunks():
    from spatialvla.executor import ChunkExecutor

    script = _Script(4)
    with pytest.raises(ValueError, match=r"execution must be one of \('chunk', 'receding', 'ensemble'\)"):
        ChunkExecutor(script, 4, execution="chunks")
    with pytest.raises(ValueError, match=r"replan_every must be in \[1, 4\]"):
        ChunkExecutor(script, 4, execution="receding", replan_every=5)
    with pytest.raises(ValueError, match="ensemble_decay must be a finite number"):
        ChunkExecutor(script, 4, ensemble_decay=float("nan"))
    with pytest.raises(ValueError, match="sticky_gripper must be >= 0"):
        ChunkExecutor(script, 4, sticky_gripper=-1)
    with pytest.raises(ValueError, match="chunk queue only"):
        ChunkExecutor(script, 4, execution="ensemble", prefetch=True)
    with pytest.raises(ValueError, match=r"prefetch_at must be in \[0, 3\]"):
        ChunkExecutor(script, 4, prefetch=True, prefetch_at=4)
    ex = ChunkExecutor(lambda obs: np.zeros((len(obs), 3, 7)), 4)
    with pytest.raises(ValueError, match=r"predict_chunks returned shape \(1, 3, 7\).*expected \(1, 4, 7\)"):
        ex.act(["o"])
    with pytest.raises(ValueError, match="got 2 observations for 1 episodes"):
        ex.act(["o", "p"])


# ---------------------------------------------------------------------------------------------- front ends
class _ScriptedModel(torch.nn.Module):
    """A stand-in for the model: ``predict_action`` hands out the scripted chunks, whatever the inputs."""

    def __init__(self, script: _Script, T: int) -> None:
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros(1))
        self.script = script
        self.config = type("Config", (), {"action_chunk_size": T})()

    def predict_action(self, processor=None, unnorm_key=None, **inputs):
        b = int(inputs["batch"].shape[0])
        return type("Out", (), {"actions": torch.from_numpy(self.script([None] * b))})()


class _ScriptedProcessor:
    action_chunk_size = 4
    unnorm_keys = ["robot"]

    def resolve_unnorm_keys(self, key, n):
        return ["robot"] * n

    def __call__(self, images, text, **kwargs):
        return {"batch": torch.zeros(len(images))}


class _ScriptedClient:
    metadata = {"action_chunk_size": 4}

    def __init__(self, script: _Script) -> None:
        self.script = script

    def infer(self, obs):
        return {"actions": self.script([obs])[0].astype(np.float64)}


@pytest.mark.parametrize("execution,replan_every,decay,sticky", MODES)
def test_the_three_front_ends_execute_the_same_chunks_identically(execution, replan_every, decay, sticky):
    """SpatialVLAPolicy, the simulator's ModelBatchPolicy and the robot client's RemotePolicy on the same
    chunk sequence: the same actions (the simulator's in float32, as the environments take them)."""
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    pytest.importorskip("websockets", reason="the [serve] extra is not installed")
    pytest.importorskip("msgpack", reason="the [serve] extra is not installed")
    from spatialvla.serve.client import RemotePolicy
    from spatialvla.sim.policies import ModelBatchPolicy

    settings = dict(execution=execution, replan_every=replan_every, sticky_gripper=sticky)
    processor = _ScriptedProcessor()
    local = SpatialVLAPolicy(_ScriptedModel(_Script(4), 4), processor, ensemble_decay=decay, **settings)
    sim = ModelBatchPolicy(_ScriptedModel(_Script(4), 4), processor, ensemble_decay=decay, **settings)
    remote = RemotePolicy(_ScriptedClient(_Script(4)), ensemble_decay=decay, **settings)
    sim.reset(1)
    reference = _ReferenceBatch(_Script(4), 4, execution, replan_every, decay, sticky, 1)
    obs = {"image": IMAGE, "instruction": "put", "depth_m": DEPTH_M, "intrinsic": K}
    for t in range(12):
        a = local.select_action(IMAGE, "put", depth=DEPTH_M, intrinsic=K)
        b = remote.select_action(IMAGE, "put", depth=DEPTH_M, intrinsic=K)
        (c,) = sim.act([obs])
        (want,) = reference.act([t])
        np.testing.assert_array_equal(a, want, err_msg=f"SpatialVLAPolicy step {t}")
        np.testing.assert_array_equal(b, want, err_msg=f"RemotePolicy step {t}")
        np.testing.assert_array_equal(c, want.astype(np.float32), err_msg=f"ModelBatchPolicy step {t}")
    assert local.executor.num_calls == sim.num_model_calls == remote.requests


def test_executor_prefetch_error_reaches_the_step_and_the_next_step_asks_again():
    from spatialvla.executor import ChunkExecutor

    script, calls = _Script(4), []

    def flaky(observations):
        calls.append(list(observations))
        if len(calls) == 2:
            raise ConnectionError("server went away")
        return script(observations)

    ex = ChunkExecutor(flaky, 4, prefetch=True, prefetch_at=1)
    try:
        for t in range(4):
            ex.act([f"o{t}"])  # the request of step 2 fails on the background thread
        with pytest.raises(ConnectionError, match="server went away"):
            ex.act(["o4"])
        (action,) = ex.act(["o5"])  # a fresh blocking request from this step's observation
        assert calls[-1] == ["o5"] and tuple(ex.last_origin[0]) == (4, 0)  # the failed step did not count
        np.testing.assert_array_equal(action, script.chunks[1][0])
    finally:
        ex.close()
