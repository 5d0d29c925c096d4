"""A LoRA folder of ``python -m spatialvla.train.finetune ... --adapt_grids`` is self-describing: its
``adapter_config.json`` names the base by an absolute path, and ``AutoModel.from_pretrained(lora_dir,
trust_remote_code=True)`` re-grids the base's action rows to the run's grids before loading the adapter, so
its logits equal the merged model's (never silently the base grids'); when the base's grids cannot be found
it refuses, saying to merge.

One small fine-tuning run (a subprocess, the command line as a user types it, started from another working
directory with a relative ``--model`` path) is shared by the tests.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from spatialvla.lerobot_io import write_synthetic_dataset

DATA_ARGS = [
    "--intrinsic_feature", "observation.intrinsic", "--depth_key", "observation.depth", "--augment", "false",
]  # fmt: skip


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false", HF_HUB_OFFLINE="1")
    return env


def _frames(root: Path, key: str):
    from spatialvla.train.data import SpatialVLAFrameDataset

    return SpatialVLAFrameDataset(
        root, dataset_key=key, depth_key="observation.depth", intrinsic_feature="observation.intrinsic",
        horizon=4, train=False,
    )  # fmt: skip


def _make_base(folder: Path, data: Path) -> Path:
    """A tiny random base checkpoint with grids fitted on ``data`` and a wide output head (clear logits)."""
    from spatialvla.hub import save_hub_folder
    from spatialvla.train.builders import fit_grids, pooled_actions_norm, tiny_model_and_processor
    from spatialvla.train.presets import TINY_NUM_BINS

    frames = {"syn": _frames(data, "syn")}
    torch.manual_seed(0)
    model, processor = tiny_model_and_processor(
        frames, fit_grids(pooled_actions_norm(frames), TINY_NUM_BINS, 0.5)
    )
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.5)
        model.spatial_embed_tokens.weight.normal_(0.0, 0.5)
    return save_hub_folder(model, processor, folder, title="tiny LoRA base")


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict[str, Path]:
    work = tmp_path_factory.mktemp("lora_loading")
    syn = write_synthetic_dataset(work / "syn", lengths=(8, 8), seed=0)
    new = write_synthetic_dataset(work / "new", lengths=(6, 6), seed=7)
    _make_base(work / "base", syn)
    out = work / "lora"
    cmd = [
        sys.executable, "-m", "spatialvla.train.finetune", "--model", "base", "--dataset", f"new={new}",
        "--adapt_grids", *DATA_ARGS, "--output_dir", str(out), "--max_steps", "2",
        "--per_device_train_batch_size", "2", "--learning_rate", "5e-2", "--lora_r", "4", "--lora_alpha", "8",
        "--save_steps", "100", "--use_cpu", "--report_to", "none", "--disable_tqdm", "true",
        "--dataloader_num_workers", "0", "--seed", "0",
    ]  # fmt: skip
    res = subprocess.run(cmd, cwd=work, env=_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"{cmd}\n--- stdout\n{res.stdout[-3000:]}\n--- stderr\n{res.stderr[-5000:]}"
    from spatialvla.train import merge_lora

    merged = work / "merged"
    assert merge_lora.main(["--adapter", str(out), "--out", str(merged)]) == 0
    return {"work": work, "base": work / "base", "lora": out, "merged": merged, "new": new}


def _batch(processor, root: Path):
    frames = _frames(root, "new")
    samples = [frames[i] for i in range(3)]
    return processor(
        images=[s["image"] for s in samples],
        text=[s["instruction"] for s in samples],
        intrinsic=np.stack([s["intrinsic"] for s in samples]),
        depth=[s["depth_m"] for s in samples],
        suffix_actions=np.stack([s["actions_norm"] for s in samples]),
        padding_side="right",
    )


def _logits(model, batch) -> torch.Tensor:
    with torch.no_grad():
        return model.eval()(**batch).logits


def test_adapter_names_its_base_by_an_absolute_path_and_holds_the_new_grids(run):
    adapter = json.loads((run["lora"] / "adapter_config.json").read_text())
    base = Path(adapter["base_model_name_or_path"])
    assert base.is_absolute() and base == run["base"].resolve()
    grids = json.loads((run["lora"] / "processor_config.json").read_text())["bin_policy"]
    base_grids = json.loads((run["base"] / "processor_config.json").read_text())["bin_policy"]
    assert grids != base_grids  # --adapt_grids re-fitted them: loading must re-grid


def test_auto_loaded_lora_folder_equals_the_merged_model(run, monkeypatch):
    from peft import PeftModel
    from transformers import AutoModel, AutoProcessor

    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    elsewhere = run["work"] / "elsewhere"
    elsewhere.mkdir(exist_ok=True)
    monkeypatch.chdir(elsewhere)  # the base path in the adapter resolves from any working directory
    lora = AutoModel.from_pretrained(run["lora"], trust_remote_code=True)
    merged = AutoModel.from_pretrained(run["merged"], trust_remote_code=True)
    assert any("lora_" in n for n, _ in lora.named_parameters())
    processor = AutoProcessor.from_pretrained(run["lora"], trust_remote_code=True)
    batch = _batch(processor, run["new"])
    got, want = _logits(lora, batch), _logits(merged, batch)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)

    # the defect this guards against: base grids' head rows + the adapter (no re-gridding) differ clearly
    base = SpatialVLAForConditionalGeneration.from_pretrained(run["base"])
    naive = _logits(PeftModel.from_pretrained(base, run["lora"]), batch)
    assert (naive - want).abs().max() > 1e-2

    # the same actions as the merged model
    sample = _frames(run["new"], "new")[0]
    inputs = processor(
        images=[sample["image"]], text=[sample["instruction"]], intrinsic=sample["intrinsic"],
        depth=[sample["depth_m"]], unnorm_key="new",
    )  # fmt: skip
    a = lora.predict_action(**inputs, processor=processor, unnorm_key="new")
    b = merged.predict_action(**inputs, processor=processor, unnorm_key="new")
    assert torch.equal(a.action_token_ids, b.action_token_ids)


def test_merge_script_and_auto_loading_share_one_regridding(run):
    """``merge_lora.load_lora_model`` (peft) gives the Auto-loaded numbers too."""
    from transformers import AutoModel, AutoProcessor

    from spatialvla.train.merge_lora import load_lora_model

    peft_model, processor = load_lora_model(run["lora"])
    auto = AutoModel.from_pretrained(run["lora"], trust_remote_code=True)
    batch = _batch(AutoProcessor.from_pretrained(run["lora"], trust_remote_code=True), run["new"])
    torch.testing.assert_close(_logits(peft_model, batch), _logits(auto, batch), atol=1e-6, rtol=0)


def test_lora_folder_whose_base_grids_are_unknown_refuses(run, tmp_path):
    from transformers import AutoModel

    base = tmp_path / "base_without_processor"
    shutil.copytree(run["base"], base)
    (base / "processor_config.json").unlink()
    lora = tmp_path / "lora"
    shutil.copytree(run["lora"], lora)
    config = json.loads((lora / "adapter_config.json").read_text())
    config["base_model_name_or_path"] = str(base)
    (lora / "adapter_config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"cannot tell which action grids.*merge_lora"):
        AutoModel.from_pretrained(lora, trust_remote_code=True)
