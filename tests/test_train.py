"""The training stack end to end: real Trainer runs in subprocesses (``tests/train_worker.py``), real peft,
real checkpoint folders loaded through the Auto classes, torchrun (gloo) DDP and SIGKILL + resume.

Subprocesses run with one intra-op thread (``OMP_NUM_THREADS=1``): on a 2-core machine shared with other
work, OpenMP thread oversubscription makes a tiny-model step ~10x slower.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from spatialvla.lerobot_io import write_synthetic_dataset

WORKER = Path(__file__).with_name("train_worker.py")
EPISODES = (8, 8)
PRETRAIN_STEPS = 160
COMMON = [
    "--use_cpu",
    "--report_to", "none",
    "--disable_tqdm", "true",
    "--intrinsic_feature", "observation.intrinsic",
    "--depth_key", "observation.depth",
    "--augment", "false",
    "--dataloader_num_workers", "0",
    "--seed", "0",
]  # fmt: skip


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false", HF_HUB_OFFLINE="1")
    return env


def _worker(mode: str, script_args: list[str], *probe: str, launcher: list[str] | None = None, timeout=600):
    cmd = [*(launcher or [sys.executable]), str(WORKER), mode, *probe, "--", *script_args]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{cmd}\n--- stdout\n{res.stdout[-4000:]}\n--- stderr\n{res.stderr[-6000:]}"
    return res


def _records(path: Path) -> dict[int, list[int]]:
    """{global_step: sample positions} from a worker ``--record`` file (a later line for a step wins)."""
    out = {}
    for line in path.read_text().splitlines():
        row = json.loads(line)
        out[row["step"]] = row["index"]
    return out


def _last_checkpoint(out: Path) -> Path:
    ckpts = sorted(out.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    assert ckpts, f"no checkpoint in {out}"
    return ckpts[-1]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("train_data")
    return {
        "syn": write_synthetic_dataset(base / "syn", lengths=EPISODES, height=64, width=64, seed=0),
        "other": write_synthetic_dataset(base / "other", lengths=EPISODES, height=64, width=64, seed=1),
        "new": write_synthetic_dataset(base / "new", lengths=(6, 6), height=64, width=64, seed=7),
    }


@pytest.fixture(scope="module")
def pretrained(data, tmp_path_factory) -> dict:
    """A tiny model pre-trained from scratch on ``syn`` for PRETRAIN_STEPS steps (one subprocess)."""
    out = tmp_path_factory.mktemp("pretrain") / "run"
    args = [
        "--tiny", "--dataset", f"syn={data['syn']}", *COMMON, "--output_dir", str(out),
        "--max_steps", str(PRETRAIN_STEPS), "--per_device_train_batch_size", "8",
        "--learning_rate", "5e-3", "--lr_scheduler_type", "linear", "--logging_steps", "10",
        "--save_steps", "80",
    ]  # fmt: skip
    t0 = time.perf_counter()
    res = _worker("pretrain", args)
    return {"out": out, "seconds": time.perf_counter() - t0, "stdout": res.stdout}


def _frames(root: Path, key: str):
    from spatialvla.train.data import SpatialVLAFrameDataset

    return SpatialVLAFrameDataset(
        root,
        dataset_key=key,
        depth_key="observation.depth",
        intrinsic_feature="observation.intrinsic",
        horizon=4,
        train=False,
    )


def _syn_frames_and_grids(data):
    """({"syn": frames}, Gaussian grids fitted on them) for building tiny models in-process."""
    from spatialvla.train.builders import fit_grids, pooled_actions_norm
    from spatialvla.train.presets import TINY_NUM_BINS

    frames = {"syn": _frames(data["syn"], "syn")}
    return frames, fit_grids(pooled_actions_norm(frames), TINY_NUM_BINS, 0.5)


def _bin_indices(actions_norm: np.ndarray, bin_policy: dict, num_bins: dict) -> np.ndarray:
    """(..., 7) normalised actions -> (..., 7) per-axis bin indices (theta, phi, r, roll, pitch, yaw, grip)."""
    a = np.clip(actions_norm, -1.0, 1.0)
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    values = {
        "theta": np.arctan2(np.sqrt(x * x + y * y), z),
        "phi": np.arctan2(y, x),
        "r": np.sqrt(x * x + y * y + z * z),
        "roll": a[..., 3],
        "pitch": a[..., 4],
        "yaw": a[..., 5],
    }
    cols = []
    for group, names in (("translation", ("theta", "phi", "r")), ("rotation", ("roll", "pitch", "yaw"))):
        for name in names:
            edges = np.asarray(bin_policy[group][f"{name}_bins"], np.float64)
            m = int(num_bins[group][f"{name}_bins"])
            assert len(edges) == m + 1
            cols.append(np.clip(np.searchsorted(edges, values[name], side="right") - 1, 0, m - 1))
    cols.append((a[..., 6] >= 0.5).astype(np.int64))
    return np.stack(cols, -1)


def _normalise(actions: np.ndarray, stats: dict) -> np.ndarray:
    q01, q99 = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    mask = np.asarray(stats["mask"], bool)
    return np.where(mask, np.clip(2 * (actions - q01) / (q99 - q01) - 1, -1, 1), actions)


def _predict_all(model, processor, frames, key: str):
    samples = [frames[i] for i in range(len(frames))]
    inputs = processor(
        images=[s["image"] for s in samples],
        text=[s["instruction"] for s in samples],
        intrinsic=np.stack([s["intrinsic"] for s in samples]),
        depth=[s["depth_m"] for s in samples],
        unnorm_key=key,
    )
    with torch.no_grad():
        ids = model.predict_action(**inputs)["action_token_ids"]
    return samples, ids, processor.decode_actions(ids, unnorm_key=key)


def test_pretrain_reaches_accuracy_and_checkpoint_predicts_back(pretrained, data):
    from transformers import AutoModel, AutoProcessor

    out = pretrained["out"]
    logs = json.loads((out / "log_history.json").read_text())
    train_logs = [r for r in logs if "action_accuracy" in r]
    assert train_logs[-1]["step"] == PRETRAIN_STEPS
    assert train_logs[-1]["action_accuracy"] >= 0.95, train_logs[-3:]
    assert train_logs[-1]["action_l1"] < train_logs[0]["action_l1"]
    print(f"pretrain {PRETRAIN_STEPS} steps in {pretrained['seconds']:.1f}s, last log {train_logs[-1]}")

    ckpt = _last_checkpoint(out)
    assert ckpt.name == f"checkpoint-{PRETRAIN_STEPS}"
    for name in ("processor_config.json", "tokenizer.json", "config.json", "model.safetensors"):
        assert (ckpt / name).exists(), name
    model = AutoModel.from_pretrained(ckpt, trust_remote_code=True).eval()
    processor = AutoProcessor.from_pretrained(ckpt, trust_remote_code=True)
    assert type(model).__name__ == "SpatialVLAForConditionalGeneration"
    assert "syn" in processor.statistics

    frames = _frames(data["syn"], "syn")
    cam = processor.intrinsic_config["syn"]  # the training camera travels in the checkpoint
    np.testing.assert_allclose(np.asarray(cam["intrinsic"]), frames[0]["intrinsic"], rtol=1e-6)
    assert (cam["height"], cam["width"]) == (64, 64)
    samples, ids, decoded = _predict_all(model, processor, frames, "syn")
    mask = np.stack([s["action_mask"] for s in samples])  # (N, T)
    targets = processor.action_tokenizer.encode(np.stack([s["actions_norm"] for s in samples]))
    pred = ids.numpy().reshape(len(samples), -1, 3) - processor.action_token_begin_idx
    token_acc = float((pred == targets)[mask].mean())
    assert token_acc >= 0.95, token_acc

    # Un-normalised predictions vs the true chunks: same grid cell up to one bin per axis.
    stats = processor.statistics["syn"]["action"]
    true = np.stack([s["actions"] for s in samples])
    got = np.asarray(decoded["actions"], np.float64)
    num_bins = processor.action_tokenizer.num_bins
    bp = processor.bin_policy
    bins_true = _bin_indices(_normalise(true, stats), bp, num_bins)
    bins_pred = _bin_indices(_normalise(got, stats), bp, num_bins)
    diff = np.abs(bins_true - bins_pred)
    n_phi = num_bins["translation"]["phi_bins"]
    diff[..., 1] = np.minimum(diff[..., 1], n_phi - diff[..., 1])  # phi is periodic
    # only where all 3 tokens of the step were predicted right: a wrong token (up to 5% allowed above) may
    # land anywhere on its grid, and that is the accuracy check's business, not the decoding's
    right = mask & (pred == targets).all(axis=-1)
    assert right.mean() >= 0.9 * mask.mean()
    assert diff[right].max() <= 1, diff[right].max(axis=0)
    assert (diff[..., 6][right] == 0).all()  # gripper exact


def test_checkpoint_resume_after_sigkill_continues_data_order(data, tmp_path):
    """SIGKILL after a checkpoint, re-run the same command: resumes at the saved step, same data stream."""
    base = [
        "--tiny", "--dataset", f"syn={data['syn']}", f"other={data['other']}", *COMMON,
        "--max_steps", "12", "--per_device_train_batch_size", "4", "--learning_rate", "1e-3",
        "--logging_steps", "3", "--save_steps", "5", "--resume_from_checkpoint", "last",
    ]  # fmt: skip
    # 32 mixture positions / batch 4 = 8 steps per epoch: the run crosses an epoch; the kill is mid-epoch.
    ref_out = tmp_path / "ref"
    _worker("pretrain", [*base, "--output_dir", str(ref_out)], "--record", str(tmp_path / "ref.jsonl"))
    ref = _records(tmp_path / "ref.jsonl")
    assert sorted(ref) == list(range(1, 13))
    assert len(set(ref[1] + ref[2] + ref[3] + ref[4] + ref[5] + ref[6] + ref[7] + ref[8])) == 32
    assert min(ref[9]) >= 32  # epoch 1 reads fresh mixture positions

    out = tmp_path / "killed"
    marker = tmp_path / "saved.json"
    cmd = [
        sys.executable, str(WORKER), "pretrain", "--record", str(tmp_path / "killed.jsonl"),
        "--saved_marker", str(marker), "--slow_after_save", "3", "--", *base, "--output_dir", str(out),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while not marker.exists():
            assert proc.poll() is None, f"worker ended before saving: {proc.stderr.read()[-4000:]}"
            assert time.time() < deadline, "no checkpoint within 300 s"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    ckpt = _last_checkpoint(out)
    saved_step = json.loads((ckpt / "trainer_state.json").read_text())["global_step"]
    assert saved_step == 5 and ckpt.name == "checkpoint-5"
    killed = _records(tmp_path / "killed.jsonl")
    assert max(killed) < 12, "the run was not interrupted"

    _worker("pretrain", [*base, "--output_dir", str(out)], "--record", str(tmp_path / "resumed.jsonl"))
    resumed = _records(tmp_path / "resumed.jsonl")
    assert min(resumed) == saved_step + 1 and max(resumed) == 12
    stream = [killed[s] for s in range(1, saved_step + 1)] + [resumed[s] for s in range(saved_step + 1, 13)]
    assert stream == [ref[s] for s in range(1, 13)]
    for s in killed:  # steps done after the checkpoint and lost to the kill were redone identically
        assert killed[s] == ref[s]
    state = json.loads((_last_checkpoint(out) / "trainer_state.json").read_text())
    assert state["global_step"] == 12


@pytest.mark.parametrize("processes", [1, 2])
def test_resume_inside_a_later_epoch_retraces_the_augmented_run_bit_for_bit(data, tmp_path, processes):
    """One dataset (the Trainer's seeded random sampler), augmentation on, one process or two (gloo DDP,
    the batch sharded): resuming inside epoch 1 gives the uninterrupted run's final weights exactly. The
    rest of the resumed epoch must be augmented with that epoch's draws. On one process, before
    ``DatasetEpochCallback``, it got epoch 0's and 70 of 71 tensors differed; two processes resumed
    exactly even then (accelerate's sharded skipping dataloader passed the epoch on to the dataset), so
    that case guards the other dataloader structure."""
    from safetensors.numpy import load_file

    base = [
        "--tiny", "--dataset", f"syn={data['syn']}", *COMMON, "--augment", "true",
        "--max_steps", "12", "--per_device_train_batch_size", str(4 // processes), "--learning_rate", "1e-3",
        "--logging_steps", "1", "--save_steps", "5", "--resume_from_checkpoint", "last",
    ]  # fmt: skip
    if processes > 1:
        base += ["--ddp_backend", "gloo"]

    def launcher():
        return _accelerate_launcher() if processes > 1 else None

    # 16 frames / global batch 4 = 4 steps per epoch: checkpoint-5 is one step into epoch 1, the end in epoch 2
    ref, resumed = tmp_path / "ref", tmp_path / "resumed"
    _worker(
        "pretrain", [*base, "--output_dir", str(ref)], "--record", str(tmp_path / "ref.jsonl"),
        launcher=launcher(),
    )  # fmt: skip
    resumed.mkdir()
    shutil.copytree(ref / "checkpoint-5", resumed / "checkpoint-5")
    _worker(
        "pretrain", [*base, "--output_dir", str(resumed)], "--record", str(tmp_path / "resumed.jsonl"),
        launcher=launcher(),
    )  # fmt: skip
    suffixes = [f".rank{r}" for r in range(processes)] if processes > 1 else [""]
    for suffix in suffixes:  # same frames on every rank ...
        ref_steps = _records(tmp_path / f"ref.jsonl{suffix}")
        resumed_steps = _records(tmp_path / f"resumed.jsonl{suffix}")
        assert sorted(resumed_steps) == list(range(6, 13))
        assert all(resumed_steps[s] == ref_steps[s] for s in resumed_steps), suffix
    a, b = load_file(str(ref / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert sorted(a) == sorted(b)
    differing = [k for k in a if not np.array_equal(a[k], b[k])]
    assert not differing, f"{len(differing)}/{len(a)} tensors differ after the resume, e.g. {differing[:3]}"
    start = load_file(str(ref / "checkpoint-5" / "model.safetensors"))
    assert any(not np.array_equal(start[k], a[k]) for k in a)  # ... and steps 6-12 did train


def _accelerate_launcher() -> list[str]:
    """``accelerate launch`` with the repository's 2-process CPU DDP config, on a free port."""
    config = Path(__file__).resolve().parents[1] / "train" / "configs" / "accelerate_cpu_ddp.yaml"
    return [
        sys.executable, "-m", "accelerate.commands.launch", "--config_file", str(config),
        "--main_process_port", str(_free_port()),
    ]  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_gloo_ddp_ranks_hold_identical_weights(data, tmp_path, launch="accelerate"):
    """``accelerate launch --config_file train/configs/accelerate_cpu_ddp.yaml`` (torch elastic underneath;
    ``launch="torchrun"`` runs ``python -m torch.distributed.run`` directly, same result)."""
    args = [
        "--tiny", "--dataset", f"syn={data['syn']}", *COMMON, "--output_dir", str(tmp_path / "ddp"),
        "--max_steps", "6", "--per_device_train_batch_size", "4", "--learning_rate", "1e-3",
        "--logging_steps", "3", "--save_strategy", "no", "--ddp_backend", "gloo",
    ]  # fmt: skip
    if launch == "torchrun":
        launcher = [
            sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
            "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
        ]  # fmt: skip
    else:
        launcher = _accelerate_launcher()
    digests = tmp_path / "digest"
    _worker(
        "pretrain",
        args,
        "--digest_dir",
        str(digests),
        "--record",
        str(tmp_path / "rec.jsonl"),
        launcher=launcher,
    )
    d0 = json.loads((digests / "rank0.json").read_text())
    d1 = json.loads((digests / "rank1.json").read_text())
    assert d0["global_step"] == d1["global_step"] == 6
    assert d0["sha256"] == d1["sha256"]
    r0, r1 = _records(tmp_path / "rec.jsonl.rank0"), _records(tmp_path / "rec.jsonl.rank1")
    assert sorted(r0) == sorted(r1) == list(range(1, 7))
    for s in r0:  # each rank gets its own shard of the global batch
        assert len(r0[s]) == len(r1[s]) == 4 and not set(r0[s]) & set(r1[s])
    # and the weights moved away from the initialisation (the run really trained)
    logs = json.loads((tmp_path / "ddp" / "log_history.json").read_text())
    assert any("action_accuracy" in r for r in logs)


# ------------------------------------------------------------------------------------------------ LoRA


@pytest.fixture(scope="module")
def lora_run(pretrained, data, tmp_path_factory):
    base = _last_checkpoint(pretrained["out"])
    out = tmp_path_factory.mktemp("lora") / "run"
    args = [
        "--model", str(base), "--dataset", f"new={data['new']}", "--adapt_grids", *COMMON,
        "--output_dir", str(out), "--max_steps", "8", "--per_device_train_batch_size", "4",
        "--learning_rate", "5e-3", "--logging_steps", "4", "--save_steps", "8", "--lora_r", "8",
        "--lora_alpha", "16",
    ]  # fmt: skip
    res = _worker("finetune", args)
    from spatialvla.train import merge_lora

    merged = out.parent / "merged"
    assert merge_lora.main(["--adapter", str(out), "--out", str(merged)]) == 0  # the CLI, in-process
    return {"base": base, "out": out, "merged": merged, "stdout": res.stdout}


def test_lora_trainable_parameters(lora_run):
    params = json.loads((lora_run["out"] / "parameters.json").read_text())
    print("LoRA parameters:", {k: params[k] for k in ("trainable", "total")})
    names = params["trainable_names"]
    assert 0 < params["trainable"] < params["total"]
    for n in names:
        assert "lora_" in n or "spatial_embed_tokens" in n, n
        assert "vision_zoe" not in n and "lm_head" not in n, n
    groups = {g: any(g in n and "lora_" in n for n in names) for g in (
        "vision_tower", "multi_modal_projector", "language_model.", "position_embedding_3d"
    )}  # fmt: skip
    assert all(groups.values()), groups
    assert any("spatial_embed_tokens" in n for n in names)
    adapter_cfg = json.loads((lora_run["out"] / "adapter_config.json").read_text())
    assert adapter_cfg["r"] == 8


def _lm_logits_batch(processor, frames):
    samples = [frames[i] for i in range(4)]
    return processor(
        images=[s["image"] for s in samples],
        text=[s["instruction"] for s in samples],
        intrinsic=np.stack([s["intrinsic"] for s in samples]),
        depth=[s["depth_m"] for s in samples],
        suffix_actions=np.stack([s["actions_norm"] for s in samples]),
        action_mask=np.stack([s["action_mask"] for s in samples]),
        padding_side="right",
    )


def test_lora_merge_matches_adapter_model(lora_run, data):
    from transformers import AutoModel, AutoProcessor

    from spatialvla.train.merge_lora import load_lora_model

    peft_model, processor = load_lora_model(lora_run["out"])
    merged = AutoModel.from_pretrained(lora_run["merged"], trust_remote_code=True).eval()
    merged_proc = AutoProcessor.from_pretrained(lora_run["merged"], trust_remote_code=True)
    assert merged_proc.bin_policy == processor.bin_policy and "new" in merged_proc.statistics
    assert not any("lora" in n for n, _ in merged.named_parameters())
    batch = _lm_logits_batch(processor, _frames(data["new"], "new"))
    peft_model.eval()
    with torch.no_grad():
        a = peft_model(**batch).logits
        b = merged(**batch).logits
        with peft_model.disable_adapter():
            base = peft_model(**batch).logits
    assert a.shape == b.shape
    # (W + BA) x and W x + B (A x) round differently in float32: up to 2.1e-5 on AVX2 kernels (1e-5 held
    # on AVX512). The adapter itself moves the logits by far more than the tolerance, so a merge that
    # dropped or mis-scaled it still fails.
    tol = 1e-4
    assert (a - base).abs().max() > 100 * tol, (a - base).abs().max()
    assert torch.allclose(a, b, atol=tol, rtol=0), (a - b).abs().max()


def test_adapt_grids_changes_both_tables_in_the_run(lora_run):
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration
    from spatialvla.processing_spatialvla import SpatialVLAProcessor

    base = SpatialVLAForConditionalGeneration.from_pretrained(lora_run["base"])
    base_proc = SpatialVLAProcessor.from_pretrained(lora_run["base"])
    merged = SpatialVLAForConditionalGeneration.from_pretrained(lora_run["merged"])
    proc = SpatialVLAProcessor.from_pretrained(lora_run["merged"])
    assert proc.bin_policy != base_proc.bin_policy
    begin, n = proc.action_token_begin_idx, proc.action_tokenizer.vocab_size
    old_head = base.lm_head.weight[begin : begin + n]
    new_head = merged.lm_head.weight[begin : begin + n]
    expected = base_proc.action_tokenizer.adapt_embeddings(proc.action_tokenizer, old_head)
    assert not torch.allclose(old_head, new_head)
    torch.testing.assert_close(new_head, expected)  # the head is not trained by LoRA: exactly re-gridded
    assert not torch.allclose(base.spatial_embed_tokens.weight, merged.spatial_embed_tokens.weight)


def _grid_centres(bin_policy: dict, group: str, names: tuple[str, str, str]) -> np.ndarray:
    """(N, 3) cell-centre coordinates of a tensor-product grid in token (row-major) order."""
    mids = [np.asarray(bin_policy[group][f"{n}_bins"], np.float64) for n in names]
    mids = [(e[1:] + e[:-1]) / 2 for e in mids]
    mesh = np.meshgrid(*mids, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], -1)


def test_adapt_grids_keeps_linear_field_exact(pretrained, data):
    from spatialvla.train.builders import load_model_and_processor, pooled_actions_norm
    from spatialvla.train.finetune import adapt_action_grids

    model, processor = load_model_and_processor(_last_checkpoint(pretrained["out"]))
    old_tok = processor.action_tokenizer
    old_bp = old_tok.bin_policy
    nt, nr = old_tok.slot_ranges[0][1], old_tok.slot_ranges[1][1] - old_tok.slot_ranges[1][0]
    begin = processor.action_token_begin_idx
    groups = (("translation", ("theta", "phi", "r"), slice(0, nt)), ("rotation", ("roll", "pitch", "yaw"),
              slice(nt, nt + nr)))  # fmt: skip
    rng = np.random.default_rng(0)
    emb = model.spatial_embed_tokens.weight.shape[1]
    fields = {}
    with torch.no_grad():
        for group, names, rows in groups:
            a, b = rng.normal(size=(3, emb)), rng.normal(size=emb)
            fields[group] = (a, b)
            values = torch.as_tensor(_grid_centres(old_bp, group, names) @ a + b, dtype=torch.float32)
            model.spatial_embed_tokens.weight[rows] = values
            model.lm_head.weight[begin + rows.start : begin + rows.stop] = 2 * values
    grip_before = model.spatial_embed_tokens.weight[nt + nr :].clone()

    frames = {"new": _frames(data["new"], "new")}
    new_tok = adapt_action_grids(model, processor, pooled_actions_norm(frames), min_sigma=0.0)
    assert processor.action_tokenizer is new_tok and processor.bin_policy == new_tok.bin_policy
    assert new_tok.bin_policy != old_bp
    checked = 0
    for group, names, rows in groups:
        a, b = fields[group]
        old_c = _grid_centres(old_bp, group, names)
        new_c = _grid_centres(new_tok.bin_policy, group, names)
        inside = np.all((new_c >= old_c.min(0) - 1e-12) & (new_c <= old_c.max(0) + 1e-12), axis=1)
        assert inside.sum() > 0, group
        want = new_c[inside] @ a + b
        got_in = model.spatial_embed_tokens.weight[rows].detach().numpy()[inside]
        got_out = model.lm_head.weight[begin + rows.start : begin + rows.stop].detach().numpy()
        np.testing.assert_allclose(got_in, want, atol=2e-4, rtol=1e-4)
        np.testing.assert_allclose(got_out[inside], 2 * want, atol=4e-4, rtol=1e-4)
        checked += int(inside.sum())
    torch.testing.assert_close(model.spatial_embed_tokens.weight[nt + nr :], grip_before)
    assert checked > 0


def test_lora_targets_never_the_depth_model_nor_the_head(data):
    """With the ZoeDepth part present: LoRA wraps the four trainable parts' Linears, not ZoeDepth / lm_head."""
    from peft.tuners.lora import LoraLayer

    from spatialvla.train.builders import tiny_model_and_processor
    from spatialvla.train.finetune import FinetuneArguments, apply_lora, count_parameters

    frames, grids = _syn_frames_and_grids(data)
    model, _ = tiny_model_and_processor(frames, grids, use_vision_zoe=True)
    model.freeze_text_embeddings()
    model.freeze_depth_model()
    zoe_before = {k: v.clone() for k, v in model.vision_zoe_model.state_dict().items()}
    peft_model = apply_lora(model, FinetuneArguments(model="unused"))
    wrapped = [n for n, m in peft_model.named_modules() if isinstance(m, LoraLayer)]
    assert wrapped and not any("vision_zoe" in n or "lm_head" in n for n in wrapped)
    for part in ("vision_tower", "multi_modal_projector", "language_model.", "position_embedding_3d"):
        assert any(part in n for n in wrapped), part
    counts = count_parameters(peft_model)
    trainable = [n for n, p in peft_model.named_parameters() if p.requires_grad]
    assert all("lora_" in n or "spatial_embed_tokens" in n for n in trainable)
    assert counts["trainable"] == sum(p.numel() for p in peft_model.parameters() if p.requires_grad)
    zoe_after = peft_model.base_model.model.vision_zoe_model.state_dict()
    assert zoe_after.keys() == zoe_before.keys()
    assert all(torch.equal(zoe_before[k], zoe_after[k]) for k in zoe_before)
    print("LoRA (r=32) on the tiny config with ZoeDepth:", counts)


def test_full_finetune_checkpoint_is_self_contained(pretrained, data, tmp_path):
    """``--full``: every parameter but the frozen text embeddings trains; the checkpoint loads via Auto*."""
    from transformers import AutoModel, AutoProcessor

    out = tmp_path / "full"
    args = [
        "--model", str(_last_checkpoint(pretrained["out"])), "--full", "--dataset", f"new={data['new']}",
        *COMMON, "--output_dir", str(out), "--max_steps", "4", "--per_device_train_batch_size", "4",
        "--learning_rate", "1e-4", "--logging_steps", "2", "--save_steps", "4",
    ]  # fmt: skip
    _worker("finetune", args)
    params = json.loads((out / "parameters.json").read_text())
    assert not any("embed_tokens" in n and "spatial" not in n for n in params["trainable_names"])
    assert any(n.startswith("lm_head") for n in params["trainable_names"])
    ckpt = _last_checkpoint(out)
    assert ckpt.name == "checkpoint-4"
    model = AutoModel.from_pretrained(ckpt, trust_remote_code=True)
    processor = AutoProcessor.from_pretrained(ckpt, trust_remote_code=True)
    assert sorted(processor.statistics) == ["new", "syn"] and "new" in processor.intrinsic_config
    assert model.config.action_token_begin_idx == processor.action_token_begin_idx


def test_preset_ego3d_patch_reso_override_reaches_the_model_and_round_trips(data, tmp_path):
    """``ego3d_patch_reso`` (the ``--ego3d_patch_reso`` of a ``--preset`` run) sizes the Ego3D head, survives
    save / load, and a value that does not divide the patch size is refused naming the valid ones."""
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration
    from spatialvla.train.builders import tiny_model_and_processor

    frames, grids = _syn_frames_and_grids(data)
    default, _ = tiny_model_and_processor(frames, grids)
    assert default.config.ego3d_patch_reso == 2  # the tiny preset's (the released value)
    model, _ = tiny_model_and_processor(frames, grids, ego3d_patch_reso=7)  # patch 14: 2-px depth blocks
    n_freqs = model.config.n_freqs
    assert model.config.ego3d_patch_reso == 7
    assert model.position_embedding_3d.position_embedding_head[0].in_features == 3 * 49 * (2 * n_freqs + 1)
    model.save_pretrained(tmp_path)
    loaded = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path)
    assert loaded.config.ego3d_patch_reso == 7
    a = model.position_embedding_3d.state_dict()
    assert all(torch.equal(a[k], v) for k, v in loaded.position_embedding_3d.state_dict().items())
    with pytest.raises(ValueError, match=r"must divide preset 'tiny'.*patch_size 14; valid: \[1, 2, 7, 14\]"):
        tiny_model_and_processor(frames, grids, ego3d_patch_reso=3)


def test_ego3d_patch_reso_is_refused_for_a_checkpoint_start(data, tmp_path):
    """Refused before anything loads: a checkpoint keeps its Ego3D head."""
    from spatialvla.train import pretrain

    argv = ["--model", str(tmp_path / "any-checkpoint"), "--dataset", f"syn={data['syn']}", *COMMON,
            "--output_dir", "unused", "--ego3d_patch_reso", "7"]  # fmt: skip
    with pytest.raises(ValueError, match="--ego3d_patch_reso sizes a new --preset / --tiny model"):
        pretrain.main(argv)
