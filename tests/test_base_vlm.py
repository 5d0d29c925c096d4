"""Pre-training starts from a base VLM: tiny random PaliGemma2 + tiny ZoeDepth -> SpatialVLA (train/base_vlm.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image
from transformers import (
    PaliGemmaConfig,
    PaliGemmaForConditionalGeneration,
    SiglipImageProcessorPil,
    ZoeDepthForDepthEstimation,
)

from spatialvla.configuration_spatialvla import SpatialVLAConfig
from spatialvla.lerobot_io import write_synthetic_dataset
from spatialvla.tiny_tokenizer import build_tiny_tokenizer
from spatialvla.train.base_vlm import spatialvla_from_paligemma
from spatialvla.train.grids import fit_gaussians, gaussian_grids
from spatialvla.train.presets import TINY_NUM_BINS

HIDDEN = 48  # sqrt(48) is not a power of two, so the image-feature rescaling rounds (as at 2304)
BASE_VOCAB = 1239  # the tiny tokenizer without action tokens: <image> = 1238
PAD_ROWS = 9  # PaliGemma2's table is padded past the tokenizer (257216 rows for 257153 tokens)


def _tiny_paligemma(base_vocab: int, sliding_window: int = 4096) -> PaliGemmaForConditionalGeneration:
    vocab = base_vocab + PAD_ROWS
    cfg = PaliGemmaConfig(
        vision_config=dict(
            model_type="siglip_vision_model",
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            patch_size=14,
            image_size=224,
            vision_use_head=False,
        ),
        text_config=dict(
            model_type="gemma2",
            vocab_size=vocab,
            hidden_size=HIDDEN,
            intermediate_size=2 * HIDDEN,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=HIDDEN // 4,
            query_pre_attn_scalar=HIDDEN // 4,
            sliding_window=sliding_window,
        ),
        image_token_index=base_vocab - 1,
        projection_dim=HIDDEN,
        hidden_size=HIDDEN,
        vocab_size=vocab,
    )
    torch.manual_seed(0)
    model = PaliGemmaForConditionalGeneration(cfg).eval()
    with torch.no_grad():  # non-trivial norms and biases so that a missed copy shows
        for name, p in model.named_parameters():
            if "norm" in name or name.endswith("bias"):
                p.add_(0.1 * torch.randn_like(p))
    return model


def _save_paligemma(path, sliding_window: int = 4096) -> None:
    tokenizer = build_tiny_tokenizer(num_action_tokens=0)  # PaliGemma layout: <image> is the last token
    _tiny_paligemma(len(tokenizer), sliding_window).save_pretrained(path)
    tokenizer.save_pretrained(path)
    SiglipImageProcessorPil(
        size={"height": 224, "width": 224}, do_normalize=True, image_mean=[0.5] * 3, image_std=[0.5] * 3
    ).save_pretrained(path)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("base_vlm")
    _save_paligemma(root / "paligemma")
    torch.manual_seed(1)
    ZoeDepthForDepthEstimation(SpatialVLAConfig.tiny().vision_zoe_config).save_pretrained(root / "zoe")
    return root


@pytest.fixture(scope="module")
def grids():
    actions = np.random.default_rng(0).uniform(-1, 1, (256, 7))
    gaussians = fit_gaussians(actions)
    return gaussian_grids(gaussians, num_bins=TINY_NUM_BINS, min_sigma=0.5)


@pytest.fixture(scope="module")
def converted(dirs, grids):
    model, processor = spatialvla_from_paligemma(
        dirs / "paligemma", grids, zoedepth_dir=dirs / "zoe", attention_mode="prefix"
    )
    pg = PaliGemmaForConditionalGeneration.from_pretrained(dirs / "paligemma").eval()
    return model.eval(), processor, pg


def _eq(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and torch.equal(a, b)


def test_every_copied_tensor_equals_the_source(converted, dirs):
    model, processor, pg = converted
    n = len(build_tiny_tokenizer(num_action_tokens=0))
    ours = model.state_dict()
    src = {f"model.vision_tower.{k}": v for k, v in pg.model.vision_tower.state_dict().items()}
    src.update(
        {
            f"model.multi_modal_projector.{k}": v
            for k, v in pg.model.multi_modal_projector.state_dict().items()
        }
    )
    for k, v in pg.model.language_model.state_dict().items():
        if k != "embed_tokens.weight":
            src[f"model.language_model.{k}"] = v
    assert len(src) > 40
    bad = [k for k, v in src.items() if not _eq(ours[k], v)]
    assert not bad, bad
    # every vision / decoder tensor of ours came from the source (nothing left at random init)
    ours_copied = [
        k
        for k in ours
        if k.startswith(("model.vision_tower.", "model.multi_modal_projector.", "model.language_model."))
        and k != "model.language_model.embed_tokens.weight"
    ]
    assert sorted(ours_copied) == sorted(src)
    pg_embed = pg.get_input_embeddings().weight
    assert _eq(model.get_input_embeddings().weight[:n], pg_embed[:n])
    assert _eq(model.get_output_embeddings().weight[:n], pg.lm_head.weight[:n])
    zoe = ZoeDepthForDepthEstimation.from_pretrained(dirs / "zoe").state_dict()
    zoe_ours = model.vision_zoe_model.state_dict()
    assert zoe.keys() == zoe_ours.keys()
    assert all(_eq(zoe_ours[k], v) for k, v in zoe.items())
    assert not any(p.requires_grad for p in model.vision_zoe_model.parameters())


def test_layout_and_new_rows(converted, grids):
    model, processor, pg = converted
    cfg = model.config
    n = len(build_tiny_tokenizer(num_action_tokens=0))
    v = grids.vocab_size
    assert (cfg.image_token_index, cfg.action_token_begin_idx, cfg.spatial_token_num) == (n - 1, n, v)
    assert cfg.vocab_size == cfg.text_config.vocab_size == n + v == len(processor.tokenizer)
    assert cfg.image_token_index == pg.config.image_token_id == pg.config.image_token_index
    assert cfg.action_slot_sizes == [hi - lo for lo, hi in grids.slot_ranges]
    assert cfg.use_vision_zoe and not cfg.text_config.tie_word_embeddings
    embed, head = model.get_input_embeddings().weight, model.get_output_embeddings().weight
    assert embed.data_ptr() != head.data_ptr()  # untied
    # new rows: mean of the base rows + small noise, the same start for lm_head / embed / spatial table
    base = pg.get_input_embeddings().weight[:n]
    new = head[n:]
    assert _eq(new, embed[n:]) and _eq(new, model.spatial_embed_tokens.weight)
    assert (new - base.mean(0)).abs().max() < 0.1 * base.std(0).max()
    assert new.std(0).min() > 0  # the action tokens differ from each other
    # Ego3D MLP keeps the released init: tiny xavier weights, zero biases
    head3d = model.position_embedding_3d.position_embedding_head
    assert float(head3d[3].weight.detach().abs().max()) < 0.01 and not head3d[3].bias.any()


def test_processor_tokens_contiguous_and_round_trip(converted, grids, tmp_path):
    model, processor, pg = converted
    tok = processor.tokenizer
    n = model.config.action_token_begin_idx
    names = [f"<ACTION{i:05d}>" for i in range(grids.vocab_size)]
    assert tok.convert_tokens_to_ids(names) == list(range(n, n + grids.vocab_size))
    assert tok.convert_ids_to_tokens(list(range(n, n + grids.vocab_size))) == names
    text = "put the red cube on the plate"
    base_ids = build_tiny_tokenizer(num_action_tokens=0)(text, add_special_tokens=False)["input_ids"]
    assert tok(text, add_special_tokens=False)["input_ids"] == base_ids  # base tokenisation unchanged
    assert tok(names[5] + names[129], add_special_tokens=False)["input_ids"] == [n + 5, n + 129]
    assert processor.image_processor.do_normalize is False and processor.num_image_tokens == 256

    actions = np.random.default_rng(2).uniform(-0.9, 0.9, (2, 4, 7))
    ids = processor.encode_actions(actions)
    assert ids.min() >= n and ids.max() < n + grids.vocab_size
    text_back = tok.decode(ids[0].tolist())
    assert tok(text_back, add_special_tokens=False)["input_ids"] == ids[0].tolist()
    offsets = (ids - n).reshape(2, 4, 3)
    np.testing.assert_array_equal(offsets, grids.encode(actions))

    processor.save_pretrained(tmp_path)
    from spatialvla.processing_spatialvla import SpatialVLAProcessor

    back = SpatialVLAProcessor.from_pretrained(tmp_path)
    assert back.action_token_begin_idx == n and len(back.tokenizer) == len(tok)
    np.testing.assert_array_equal(back.encode_actions(actions), ids)


def _zero_ego3d(model):
    with torch.no_grad():
        for layer in model.position_embedding_3d.position_embedding_head:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()


def _inputs(processor):
    img = Image.fromarray(np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    batch = processor(images=[img], text=["put the red cube on the plate"])
    suffix = torch.tensor([[7, 10, 13, 1]])  # plain text tokens (no action tokens) + <eos>
    ids = torch.cat([batch["input_ids"], suffix], 1)
    tt = torch.cat([torch.zeros_like(batch["input_ids"]), torch.ones_like(suffix)], 1)
    return ids, tt, batch["pixel_values"], batch["intrinsic"]


def _logit_diffs(model, pg, processor):
    """max |ours - PaliGemma| over the base vocabulary: prefix (token_type_ids), causal, text only."""
    n = model.config.action_token_begin_idx
    ids, tt, pv, k = _inputs(processor)
    depth = torch.ones(1, 1, 224, 224)
    out = {}
    with torch.no_grad():
        ref_prefix = pg(input_ids=ids, pixel_values=(pv - 0.5) / 0.5, token_type_ids=tt).logits
        ref_causal = pg(input_ids=ids, pixel_values=(pv - 0.5) / 0.5).logits  # no token types: causal
        text = ids[:, 256:]
        ref_text = pg(input_ids=text).logits
        for mode, ref in (("prefix", ref_prefix), ("causal", ref_causal)):
            model.config.attention_mode = mode
            ours = model(
                input_ids=ids, pixel_values=pv, intrinsic=k, depth=depth, token_type_ids=tt, logits_to_keep=0
            ).logits
            out[mode] = float((ours[..., :n] - ref[..., :n]).abs().max())
        model.config.attention_mode = "causal"
        ours = model(input_ids=text, logits_to_keep=0).logits
        out["text"] = float((ours[..., :n] - ref_text[..., :n]).abs().max())
        out["scale"] = float(ref_prefix.abs().max())
    model.config.attention_mode = "prefix"
    return out


def test_base_vocab_logits_match_paligemma(converted):
    model, processor, pg = converted
    _zero_ego3d(model)
    diffs = _logit_diffs(model, pg, processor)
    print("max |logit diff|", diffs)
    assert diffs["scale"] > 0.1
    assert max(diffs["prefix"], diffs["causal"], diffs["text"]) < 1e-4, diffs


def test_image_rows_match_paligemma_to_rounding(converted, dirs):
    """Image rows: transformers 5 PaliGemma inserts the projector output ``proj`` as is; ours (the released
    4.47 numerics) inserts ``(proj / sqrt(h)) * sqrt(h)``, bit for bit, which equals ``proj`` up to float
    rounding (~1 ulp in float32). PaliGemma is loaded with eager attention like our SigLIP (its default
    SDPA differs from eager by ~1e-7 too)."""
    model, processor, _ = converted
    pg = PaliGemmaForConditionalGeneration.from_pretrained(dirs / "paligemma", attn_implementation="eager")
    _zero_ego3d(model)
    ids, _, pv, k = _inputs(processor)
    with torch.no_grad():
        feats = model.get_image_features(pv, k, torch.ones(1, 1, 224, 224)).pooler_output
        ours = model.embed_inputs(ids, feats)[:, :256]
        proj = pg.eval().model.get_image_features((pv - 0.5) / 0.5).pooler_output
    normalizer = torch.tensor(HIDDEN**0.5, dtype=proj.dtype)
    assert torch.equal(ours, (proj / HIDDEN**0.5) * normalizer)  # the 4.47 PaliGemma + Gemma2 formula
    assert not torch.equal(ours, proj)  # ... which is not bit-identical to transformers 5's
    torch.testing.assert_close(ours, proj, rtol=1e-6, atol=1e-7)


def test_causal_matches_past_the_sliding_window(tmp_path, grids):
    """With a sliding window shorter than the sequence (never at released sizes: 4096 vs ~270 tokens)
    the causal masks still agree."""
    _save_paligemma(tmp_path / "pg", sliding_window=16)
    model, processor = spatialvla_from_paligemma(tmp_path / "pg", grids, attention_mode="causal")
    pg = PaliGemmaForConditionalGeneration.from_pretrained(tmp_path / "pg").eval()
    _zero_ego3d(model.eval())
    assert not model.config.use_vision_zoe and model.vision_zoe_model is None
    assert _logit_diffs(model, pg, processor)["causal"] < 1e-4


def test_pretrain_cli_from_base_vlm_and_checkpoint_loads(dirs, tmp_path):
    from transformers import AutoModel, AutoProcessor

    data = write_synthetic_dataset(tmp_path / "syn", lengths=(6, 6))
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "spatialvla.train.pretrain",
        "--base_vlm", str(dirs / "paligemma"), "--depth_model", str(dirs / "zoe"),
        "--dataset", f"syn={data}", "--intrinsic_feature", "observation.intrinsic",
        "--output_dir", str(out), "--max_steps", "3", "--per_device_train_batch_size", "2",
        "--learning_rate", "1e-3", "--save_steps", "3", "--logging_steps", "1",
        "--use_cpu", "--report_to", "none", "--disable_tqdm", "true", "--augment", "false",
        "--dataloader_num_workers", "0", "--seed", "0",
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")
    env["HF_HUB_OFFLINE"] = "1"
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"{res.stdout[-3000:]}\n{res.stderr[-5000:]}"
    ckpt = out / "checkpoint-3"
    model = AutoModel.from_pretrained(ckpt, trust_remote_code=True).eval()
    processor = AutoProcessor.from_pretrained(ckpt, trust_remote_code=True)
    assert type(model).__name__ == "SpatialVLAForConditionalGeneration"
    assert model.config.spatial_token_num == 8194 == processor.action_tokenizer.vocab_size  # released grids
    assert model.config.action_token_begin_idx == processor.action_token_begin_idx == BASE_VOCAB
    assert "syn" in processor.statistics and processor.min_sigma == 0.5
    # the frozen parts are untouched by training: the base text embedding and the depth model
    pg = PaliGemmaForConditionalGeneration.from_pretrained(dirs / "paligemma")
    n = BASE_VOCAB
    assert torch.equal(model.get_input_embeddings().weight[:n], pg.get_input_embeddings().weight[:n])
    zoe = ZoeDepthForDepthEstimation.from_pretrained(dirs / "zoe").state_dict()
    ours = model.vision_zoe_model.state_dict()
    assert all(torch.equal(ours[k], v) for k, v in zoe.items())


def test_rejects_a_tokenizer_that_is_not_the_base_layout(dirs, grids, tmp_path):
    import shutil

    bad = tmp_path / "pg"
    shutil.copytree(dirs / "paligemma", bad)
    build_tiny_tokenizer(num_action_tokens=130).save_pretrained(bad)  # already a SpatialVLA tokenizer
    with pytest.raises(ValueError, match="<image>"):
        spatialvla_from_paligemma(bad, grids)
