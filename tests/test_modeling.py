"""SpatialVLAForConditionalGeneration: fixture loading and parity with the authors' numbers, constrained
decoding, batch invariance, labels-path memory, save/load, generate() compatibility."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import (
    FIXTURE_CHECKPOINT,
    FIXTURE_DIR,
    check_fixture,
    make_prompt_batch,
    make_tiny_model,
    requires_fixture,
)
from safetensors import safe_open

from spatialvla.masks_spatialvla import build_attention_masks, positions_from_mask
from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

CALLS = [0, 1, 2]
MODES = ["prefix", "causal"]
LOGIT_ATOL = 1e-2
LOSS_RTOL = 1e-4


# ----------------------------------------------------------------------------------------------------
# fixtures: load the released-layout checkpoint once per module
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def loaded():
    check_fixture()
    model, info = SpatialVLAForConditionalGeneration.from_pretrained(
        FIXTURE_CHECKPOINT, dtype=torch.float32, output_loading_info=True
    )
    return model.eval(), info


@pytest.fixture(scope="module")
def model(loaded):
    return loaded[0]


@pytest.fixture(scope="module")
def npz():
    return {
        "a": np.load(FIXTURE_DIR / "expected.npz"),
        "causal": np.load(FIXTURE_DIR / "expected_causal.npz"),
    }


@pytest.fixture(scope="module")
def zoe_depth(model, npz):
    """ZoeDepth depth of each call's image, computed once (the slowest part of the tiny model)."""
    z = npz["a"]
    return {k: model.estimate_depth(_t(z[f"call{k}/proc_infer/pixel_values"])) for k in CALLS}


def _t(a) -> torch.Tensor:
    return torch.from_numpy(np.asarray(a))


def _infer_inputs(z, k):
    p = f"call{k}/proc_infer/"
    return {
        "input_ids": _t(z[p + "input_ids"]),
        "attention_mask": _t(z[p + "attention_mask"]),
        "pixel_values": _t(z[p + "pixel_values"]),
        "intrinsic": _t(z[p + "intrinsic"])[None],
    }


def _train_inputs(z, k):
    p = f"call{k}/proc_train/0/"
    return {
        "input_ids": _t(z[p + "input_ids"]),
        "attention_mask": _t(z[p + "attention_mask"]),
        "token_type_ids": _t(z[p + "token_type_ids"]),
        "labels": _t(z[p + "labels"]),
        "pixel_values": _t(z[f"call{k}/proc_infer/pixel_values"]),
        "intrinsic": _t(z[p + "intrinsic"])[None],
    }


class attention_mode:
    """Temporarily switch ``model.config.attention_mode``."""

    def __init__(self, model, mode):
        self.model, self.mode = model, mode

    def __enter__(self):
        self.old = self.model.config.attention_mode
        self.model.config.attention_mode = self.mode

    def __exit__(self, *exc):
        self.model.config.attention_mode = self.old


# ----------------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------------


@requires_fixture
def test_fixture_loads_with_no_missing_or_unexpected_keys(loaded):
    model, info = loaded
    assert info["missing_keys"] == [] or len(info["missing_keys"]) == 0
    assert len(info["unexpected_keys"]) == 0
    assert len(info["mismatched_keys"]) == 0
    # every tensor of the file is used, incl. the 75 renamed ZoeDepth BEiT tensors
    with safe_open(FIXTURE_CHECKPOINT / "model.safetensors", "pt") as f:
        q = f.get_tensor("vision_zoe_model.backbone.encoder.layer.0.attention.attention.query.weight")
        spatial = f.get_tensor("spatial_embed_tokens.weight")
    assert torch.equal(model.vision_zoe_model.backbone.beit.layers[0].attention.q_proj.weight, q)
    assert torch.equal(model.spatial_embed_tokens.weight, spatial)
    assert model.config.text_config._attn_implementation == "eager"
    assert not any(p.requires_grad for p in model.vision_zoe_model.parameters())


# ----------------------------------------------------------------------------------------------------
# vision parity
# ----------------------------------------------------------------------------------------------------


@requires_fixture
@pytest.mark.parametrize("k", CALLS)
def test_vision_features_parity(model, npz, zoe_depth, k):
    z = npz["a"]
    inp = _infer_inputs(z, k)
    depth = zoe_depth[k]
    assert (depth - _t(z[f"call{k}/vision/depth"])).abs().max() < 1e-4
    with torch.no_grad():
        image = model.get_image_features(
            inp["pixel_values"], _t(z[f"call{k}/vision/intrinsic_used"])[None], depth=depth
        )
    feats, used = image.pooler_output, image.depth
    expected = _t(z[f"call{k}/vision/image_features"])
    assert (feats - expected).abs().max().item() <= 1e-4
    assert torch.equal(used, depth)


@requires_fixture
def test_forward_runs_zoedepth_when_no_depth(model, npz, zoe_depth):
    """The end-to-end path (no depth given) estimates depth itself, per image."""
    z = npz["a"]
    inp = _infer_inputs(z, 2)
    with torch.no_grad():
        out = model(**inp, logits_to_keep=1)
    assert torch.equal(out.depth, zoe_depth[2])
    assert (out.image_features - _t(z["call2/vision/image_features"])).abs().max().item() <= 1e-4


@requires_fixture
@pytest.mark.parametrize("k", CALLS)
def test_sensor_depth_path(model, npz, k):
    z = npz["a"]
    inp = _infer_inputs(z, k)
    sensor = _t(z[f"call{k}/vision/depth"])
    with torch.no_grad():
        image = model.get_image_features(inp["pixel_values"], inp["intrinsic"], depth=sensor)
    feats, used = image.pooler_output, image.depth
    assert (feats - _t(z[f"call{k}/vision/image_features"])).abs().max().item() <= 1e-4
    assert torch.equal(used, sensor)


@requires_fixture
def test_sensor_depth_skips_zoedepth_and_works_without_it(model, npz):
    """With depth=, the depth model is not run (a checkpoint may omit it)."""
    z = npz["a"]
    inp = _infer_inputs(z, 0)
    zoe, model.model.vision_zoe_model = model.vision_zoe_model, None
    try:
        with torch.no_grad():
            feats = model.get_image_features(
                inp["pixel_values"], inp["intrinsic"], depth=_t(z["call0/vision/depth"])
            ).pooler_output
        with pytest.raises(ValueError, match="depth"):
            model.get_image_features(inp["pixel_values"], inp["intrinsic"])
    finally:
        model.model.vision_zoe_model = zoe
    assert (feats - _t(z["call0/vision/image_features"])).abs().max().item() <= 1e-4


@requires_fixture
def test_released_checkpoint_without_depth_model(npz):
    """use_vision_zoe=False drops the released ZoeDepth weights (sensor depth) without complaint."""
    model, info = SpatialVLAForConditionalGeneration.from_pretrained(
        FIXTURE_CHECKPOINT, use_vision_zoe=False, output_loading_info=True
    )
    assert model.vision_zoe_model is None
    assert not info["missing_keys"] and not info["unexpected_keys"]
    z = npz["a"]
    inp = _infer_inputs(z, 0)
    with torch.no_grad():
        out = model.eval()(**inp, depth=_t(z["call0/vision/depth"]), logits_to_keep=1)
    assert (out.image_features - _t(z["call0/vision/image_features"])).abs().max().item() <= 1e-4


@requires_fixture
@pytest.mark.parametrize("k", CALLS)
def test_inputs_embeds_and_positions_match(model, npz, zoe_depth, k):
    z = npz["a"]
    inp = _infer_inputs(z, k)
    with torch.no_grad():
        feats = model.get_image_features(
            inp["pixel_values"], inp["intrinsic"], depth=zoe_depth[k]
        ).pooler_output
        emb = model.embed_inputs(inp["input_ids"], feats)
    # the fixture stores embeddings before Gemma2's sqrt(hidden) normaliser
    sqrt_h = model.config.text_config.hidden_size**0.5
    assert (emb / sqrt_h - _t(z[f"call{k}/infer/inputs_embeds"])).abs().max().item() < 1e-5
    pos = positions_from_mask(inp["attention_mask"], inp["input_ids"].shape[1])
    assert torch.equal(pos, _t(z[f"call{k}/infer/position_ids"]))
    tr = _train_inputs(z, k)
    pos = positions_from_mask(tr["attention_mask"], tr["input_ids"].shape[1])
    assert torch.equal(pos, _t(z[f"call{k}/train/position_ids"]))


@requires_fixture
def test_action_rows_come_from_spatial_table(model, npz):
    z = npz["a"]
    ids = _t(z["call0/proc_train/0/input_ids"])
    with torch.no_grad():
        emb = model.embed_inputs(ids)
    sqrt_h = model.config.text_config.hidden_size**0.5
    begin = model.config.action_token_begin_idx
    act = ids[0] >= begin
    expected = model.spatial_embed_tokens.weight[ids[0, act] - begin] * sqrt_h
    assert torch.allclose(emb[0, act], expected)
    assert not torch.allclose(emb[0, act], model.get_input_embeddings()(ids)[0, act])


# ----------------------------------------------------------------------------------------------------
# masks
# ----------------------------------------------------------------------------------------------------


@requires_fixture
@pytest.mark.parametrize("k", CALLS)
def test_prefix_masks_match_authors(npz, k):
    z = npz["a"]
    tr = _train_inputs(z, k)
    masks = build_attention_masks(
        tr["attention_mask"], tr["input_ids"].shape[1], "prefix", torch.float32, tr["token_type_ids"]
    )
    allowed = masks["full_attention"] == 0
    assert torch.equal(allowed, _t(z[f"call{k}/train/attn_mask_allowed"]))
    inf = _infer_inputs(z, k)
    masks = build_attention_masks(inf["attention_mask"], inf["input_ids"].shape[1], "prefix", torch.float32)
    assert torch.equal(masks["full_attention"] == 0, _t(z[f"call{k}/infer/attn_mask_allowed"]))


def test_causal_mask_with_left_padding_and_cache():
    mask = torch.tensor([[0, 0, 1, 1, 1], [1, 1, 1, 1, 1]])
    full = build_attention_masks(mask, 5, "causal", torch.float32)["full_attention"] == 0
    expected = torch.tril(torch.ones(5, 5, dtype=torch.bool))
    assert torch.equal(full[1, 0], expected)
    assert torch.equal(full[0, 0], expected & mask[0].bool()[None])
    step = build_attention_masks(mask, 1, "causal", torch.float32)["full_attention"] == 0  # decode step
    assert step.shape == (2, 1, 1, 5) and torch.equal(step[:, 0, 0], mask.bool())
    window = (
        build_attention_masks(mask, 5, "causal", torch.float32, sliding_window=2)["sliding_attention"] == 0
    )
    assert torch.equal(window[1, 0], expected & ~torch.tril(torch.ones(5, 5, dtype=torch.bool), diagonal=-2))


# ----------------------------------------------------------------------------------------------------
# logits / loss parity
# ----------------------------------------------------------------------------------------------------


def _expected(npz, mode, k, name):
    return npz["a"][f"call{k}/{name}"] if mode == "prefix" else npz["causal"][f"call{k}/causal/{name}"]


@requires_fixture
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("k", CALLS)
def test_infer_logits_parity(model, npz, zoe_depth, mode, k):
    inp = _infer_inputs(npz["a"], k)
    with attention_mode(model, mode), torch.no_grad():
        out = model(**inp, depth=zoe_depth[k], logits_to_keep=0)
    # the fixture stores the authors' logits at some image positions and every text position
    pos = _t(_expected(npz, mode, k, "infer/logits_positions"))
    expected = _t(_expected(npz, mode, k, "infer/logits_rows"))
    assert out.logits.shape == (1, inp["input_ids"].shape[1], expected.shape[-1])
    assert (out.logits[:, pos] - expected).abs().max().item() <= LOGIT_ATOL


@requires_fixture
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("k", CALLS)
def test_train_logits_and_loss_parity(model, npz, zoe_depth, mode, k):
    inp = _train_inputs(npz["a"], k)
    inp["depth"] = zoe_depth[k]  # same image as the inference call
    with attention_mode(model, mode), torch.no_grad():
        full = model(**inp, logits_to_keep=0)
        sup = model(**inp)
    pos = _t(_expected(npz, mode, k, "train/logits_positions"))
    expected = _t(_expected(npz, mode, k, "train/logits_rows"))
    assert (full.logits[:, pos] - expected).abs().max().item() <= LOGIT_ATOL
    loss = float(_expected(npz, mode, k, "train/loss"))
    assert abs(full.loss.item() - loss) <= LOSS_RTOL * abs(loss)
    # supervised-only logits: the same numbers, only at the supervised (shifted) positions
    sel = inp["labels"][:, 1:] != -100
    assert sup.logits.shape == (int(sel.sum()), model.config.vocab_size)
    assert torch.allclose(sup.logits, full.logits[:, :-1][sel], atol=1e-5)
    assert torch.equal(sup.loss, full.loss)


@requires_fixture
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("k", CALLS)
def test_unconstrained_greedy_tokens_match(model, npz, zoe_depth, mode, k):
    inp = _infer_inputs(npz["a"], k)
    with attention_mode(model, mode):
        out = model.predict_action(**inp, depth=zoe_depth[k], unconstrained=True)
    expected = _expected(npz, mode, k, "gen/new_tokens")
    assert out["action_token_ids"].tolist() == expected.tolist()


@requires_fixture
def test_constrained_tokens_on_fixture_are_in_slot(model, npz, zoe_depth):
    inp = _infer_inputs(npz["a"], 0)
    ids = model.predict_action(**inp, depth=zoe_depth[0])["action_token_ids"][0]
    ranges = model.config.get_slot_ranges()
    assert ids.shape == (12,)
    for j, tok in enumerate(ids.tolist()):
        lo, hi = ranges[j % 3]
        assert lo <= tok < hi


# ----------------------------------------------------------------------------------------------------
# save / load
# ----------------------------------------------------------------------------------------------------


@requires_fixture
def test_save_load_round_trip_in_released_layout(model, npz, zoe_depth, tmp_path):
    model.save_pretrained(tmp_path)
    with safe_open(tmp_path / "model.safetensors", "pt") as f:
        saved_keys = set(f.keys())
    with safe_open(FIXTURE_CHECKPOINT / "model.safetensors", "pt") as f:
        released_keys = set(f.keys())
    assert saved_keys == released_keys  # written back with the released (4.47) names
    assert json.loads((tmp_path / "config.json").read_text())["_vocab_size"] == 1369
    again, info = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path, output_loading_info=True)
    again.eval()
    assert not info["missing_keys"] and not info["unexpected_keys"]
    inp = _infer_inputs(npz["a"], 1)
    with torch.no_grad():
        a = model(**inp, logits_to_keep=0)
        b = again(**inp, logits_to_keep=0)
    assert torch.equal(a.logits, b.logits)
    assert torch.equal(a.image_features, b.image_features)


# ----------------------------------------------------------------------------------------------------
# tiny random model: constrained decoding, invariance, memory, generate()
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    return make_tiny_model(seed=0)


def _assert_in_slots(ids: torch.Tensor, ranges):
    lo = torch.tensor([r[0] for r in ranges]).repeat(ids.shape[1] // 3)
    hi = torch.tensor([r[1] for r in ranges]).repeat(ids.shape[1] // 3)
    assert bool(((ids >= lo) & (ids < hi)).all())


@pytest.mark.parametrize(("mode", "n_batches"), [("causal", 4), ("prefix", 1)])
def test_constrained_decoding_100_random_prompts(tiny, mode, n_batches):
    """100 random prompts (causal, the default mode; 25 in prefix mode): every token in its slot."""
    ranges = tiny.config.get_slot_ranges()
    rng = np.random.default_rng(1)
    with attention_mode(tiny, mode):
        for batch in range(n_batches):
            lengths = rng.integers(1, 20, size=25).tolist()
            inputs = make_prompt_batch(tiny.config, lengths, seed=batch)
            ids = tiny.predict_action(**inputs)["action_token_ids"]
            assert ids.shape == (25, 3 * tiny.config.action_chunk_size)
            _assert_in_slots(ids, ranges)


def test_predict_action_output_access(tiny):
    batch = make_prompt_batch(tiny.config, [4], seed=8)
    out = tiny.predict_action(**batch)
    assert torch.equal(out.action_token_ids, out["action_token_ids"])
    assert out.actions is None and out.actions_norm is None  # no processor: nothing to decode with


def test_predict_action_rejects_unknown_keywords(tiny):
    batch = make_prompt_batch(tiny.config, [4], seed=8)
    for typo in ({"depht": batch["depth"]}, {"temperature": 0.5}, {"slot_ranges": ((0, 5),)}):
        with pytest.raises(
            TypeError, match=r"unexpected keyword argument.*accepted: \[.*'depth'.*'unnorm_key'"
        ):
            tiny.predict_action(**batch, **typo)


def test_right_padding_is_rejected(tiny):
    batch = make_prompt_batch(tiny.config, [3, 9], seed=2)
    batch["attention_mask"] = batch["attention_mask"].flip(-1)
    with pytest.raises(ValueError, match="left-padded"):
        tiny.predict_action(**batch)


def test_layout_argument_and_num_steps(tiny):
    from spatialvla.action_tokenizer import ActionTokenLayout

    inputs = make_prompt_batch(tiny.config, [4, 9], seed=3)
    narrow = ActionTokenLayout.from_offsets(((0, 5), (64, 70), (128, 130)), 1239, ("t", "r", "g"))
    ids = tiny.predict_action(**inputs, layout=narrow, num_steps=2)["action_token_ids"]
    assert ids.shape == (2, 6)
    _assert_in_slots(ids, narrow.slot_ranges)
    too_wide = ActionTokenLayout(("a",), ((1300, 1400),))
    with pytest.raises(ValueError, match="exceeds the model's vocabulary of 1369"):
        tiny.predict_action(**inputs, layout=too_wide)


@pytest.mark.parametrize("mode", MODES)
def test_batch_invariance_and_determinism(tiny, mode):
    """A sample's tokens are the same alone or left padded among others; repeated calls are identical."""
    lengths = [2, 17, 6]
    batch = make_prompt_batch(tiny.config, lengths, seed=7)
    with attention_mode(tiny, mode):
        together = tiny.predict_action(**batch)["action_token_ids"]
        again = tiny.predict_action(**batch)["action_token_ids"]
        assert torch.equal(together, again)
        raw = tiny.predict_action(**batch, unconstrained=True)["action_token_ids"]
        for i in range(len(lengths)):
            n = int(batch["attention_mask"][i].sum())
            alone = {k: v[i : i + 1] for k, v in batch.items()}
            alone["input_ids"] = alone["input_ids"][:, -n:]
            alone["attention_mask"] = alone["attention_mask"][:, -n:]
            assert torch.equal(tiny.predict_action(**alone)["action_token_ids"][0], together[i])
            if mode == "causal":
                assert torch.equal(
                    tiny.predict_action(**alone, unconstrained=True)["action_token_ids"][0], raw[i]
                )


def test_padded_logits_equal_unpadded(tiny):
    batch = make_prompt_batch(tiny.config, [3, 12], seed=5)
    n = int(batch["attention_mask"][0].sum())
    alone = {k: v[:1] for k, v in batch.items()}
    alone["input_ids"], alone["attention_mask"] = alone["input_ids"][:, -n:], alone["attention_mask"][:, -n:]
    with torch.no_grad():
        padded = tiny(**batch, logits_to_keep=0).logits[0, -n:]
        single = tiny(**alone, logits_to_keep=0).logits[0]
    assert (padded - single).abs().max().item() < 1e-4


def test_labels_path_computes_logits_only_at_supervised_positions(tiny):
    batch = make_prompt_batch(tiny.config, [5, 8], seed=2)
    ids = batch["input_ids"]
    suffix = torch.randint(tiny.config.action_token_begin_idx, tiny.config.vocab_size, (2, 13))
    ids = torch.cat([ids, suffix], dim=1)
    mask = torch.cat([batch["attention_mask"], torch.ones_like(suffix)], dim=1)
    tt = torch.cat([torch.zeros_like(batch["input_ids"]), torch.ones_like(suffix)], dim=1)
    labels = torch.where(tt.bool(), ids, torch.full_like(ids, -100))
    rows = []
    hook = tiny.lm_head.register_forward_hook(lambda m, i, o: rows.append(i[0].shape))
    try:
        out = tiny(
            input_ids=ids,
            attention_mask=mask,
            token_type_ids=tt,
            labels=labels,
            pixel_values=batch["pixel_values"],
            intrinsic=batch["intrinsic"],
            depth=batch["depth"],
        )
    finally:
        hook.remove()
    n_sup = int((labels[:, 1:] != -100).sum())
    assert n_sup == 2 * 13
    assert rows == [torch.Size([n_sup, tiny.config.text_config.hidden_size])]
    assert out.logits.shape == (n_sup, tiny.config.vocab_size)
    full = tiny(
        input_ids=ids,
        attention_mask=mask,
        token_type_ids=tt,
        labels=labels,
        pixel_values=batch["pixel_values"],
        intrinsic=batch["intrinsic"],
        depth=batch["depth"],
        logits_to_keep=0,
    )
    ref = torch.nn.functional.cross_entropy(
        full.logits[:, :-1].reshape(-1, tiny.config.vocab_size), labels[:, 1:].reshape(-1), ignore_index=-100
    )
    assert torch.allclose(out.loss, ref, rtol=1e-5)


def test_generate_matches_predict_action_unconstrained(tiny):
    batch = make_prompt_batch(tiny.config, [4, 10], seed=4)
    out = tiny.generate(
        input_ids=batch["input_ids"],
        attention_mask=batch["attention_mask"],
        pixel_values=batch["pixel_values"],
        intrinsic=batch["intrinsic"],
        depth=batch["depth"],
        max_new_tokens=12,
        do_sample=False,
    )
    ref = tiny.predict_action(**batch, unconstrained=True)["action_token_ids"]
    assert torch.equal(out[:, -12:], ref)


def test_training_step_gradients_and_freezing():
    model = make_tiny_model(seed=3, use_vision_zoe=True)
    model.train()
    model.freeze_text_embeddings()
    assert not model.vision_zoe_model.training  # frozen depth model stays in eval mode
    summary = model.trainable_parameter_summary()
    assert summary["vision_zoe_model"]["trainable"] == 0
    emb = model.get_input_embeddings().weight.numel()
    assert summary["language_model"]["trainable"] == summary["language_model"]["total"] - emb
    batch = make_prompt_batch(model.config, [3, 6], seed=1)
    batch.pop("depth")  # exercise the (two-head) ZoeDepth path
    suffix = torch.randint(model.config.action_token_begin_idx, model.config.vocab_size, (2, 13))
    ids = torch.cat([batch.pop("input_ids"), suffix], dim=1)
    mask = torch.cat([batch.pop("attention_mask"), torch.ones_like(suffix)], dim=1)
    labels = torch.full_like(ids, -100)
    labels[:, -13:] = suffix
    out = model(input_ids=ids, attention_mask=mask, labels=labels, **batch)
    out.loss.backward()
    assert model.spatial_embed_tokens.weight.grad is not None
    assert model.position_embedding_3d.position_embedding_head[0].weight.grad is not None
    assert model.get_input_embeddings().weight.grad is None
    assert all(p.grad is None for p in model.vision_zoe_model.parameters())
    assert out.depth.shape == (2, 1, 224, 224) and torch.isfinite(out.depth).all()


def test_tiny_save_load_round_trip(tiny, tmp_path):
    tiny.save_pretrained(tmp_path)
    again = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path).eval()
    batch = make_prompt_batch(tiny.config, [5], seed=9)
    assert torch.equal(
        tiny.predict_action(**batch)["action_token_ids"], again.predict_action(**batch)["action_token_ids"]
    )
    assert again.config.get_action_slot_sizes() == (64, 64, 2)


def _train_batch(model, lengths, seed=0):
    batch = make_prompt_batch(model.config, lengths, seed=seed)
    g = torch.Generator().manual_seed(seed)
    suffix = torch.randint(
        model.config.action_token_begin_idx, model.config.vocab_size, (len(lengths), 13), generator=g
    )
    ids = torch.cat([batch.pop("input_ids"), suffix], dim=1)
    mask = torch.cat([batch.pop("attention_mask"), torch.ones_like(suffix)], dim=1)
    tt = torch.zeros_like(ids)
    tt[:, -13:] = 1
    labels = torch.where(tt.bool(), ids, torch.full_like(ids, -100))
    return dict(batch, input_ids=ids, attention_mask=mask, token_type_ids=tt, labels=labels)


def test_prefix_mode_without_token_type_ids_uses_labels_as_suffix(tiny):
    batch = _train_batch(tiny, [3, 8], seed=11)
    with attention_mode(tiny, "prefix"), torch.no_grad():
        explicit = tiny(**batch, logits_to_keep=0)
        batch.pop("token_type_ids")
        implicit = tiny(**batch, logits_to_keep=0)
    assert torch.equal(explicit.logits, implicit.logits)
    assert torch.equal(explicit.loss, implicit.loss)


def test_num_items_in_batch_sums_loss(tiny):
    batch = _train_batch(tiny, [4, 6], seed=12)
    with torch.no_grad():
        mean = tiny(**batch).loss
        summed = tiny(**batch, num_items_in_batch=52).loss  # 2 x 13 supervised here, 52 over 2 micro-batches
    assert torch.allclose(summed, mean * 26 / 52, rtol=1e-6)


def test_bf16_predict_action_smoke():
    model = make_tiny_model(seed=5).to(torch.bfloat16)
    batch = make_prompt_batch(model.config, [3, 7], seed=6)
    ids = model.predict_action(**batch)["action_token_ids"]
    _assert_in_slots(ids, model.config.get_slot_ranges())


@requires_fixture
def test_end_to_end_with_processor(model, npz):
    """Real processor on the fixture image -> model: the authors' causal greedy tokens, then a constrained
    chunk decoded to (1, T, 7) actions."""
    processing = pytest.importorskip("spatialvla.processing_spatialvla")
    from PIL import Image

    spec = json.loads((FIXTURE_DIR / "inputs" / "spec.json").read_text())
    ex = spec["examples"][1]
    proc = processing.SpatialVLAProcessor.from_pretrained(FIXTURE_CHECKPOINT)
    image = Image.open(FIXTURE_DIR / "inputs" / ex["image"]).convert("RGB")
    inputs = proc(images=[image], text=[ex["instruction"]], unnorm_key=ex["unnorm_key"], return_tensors="pt")
    with attention_mode(model, "causal"):
        raw = model.predict_action(**inputs, unconstrained=True).action_token_ids
        out = model.predict_action(**inputs, processor=proc, unnorm_key=ex["unnorm_key"])
    assert raw.tolist() == npz["causal"]["call1/causal/gen/new_tokens"].tolist()
    _assert_in_slots(out.action_token_ids, model.config.get_slot_ranges())
    assert tuple(out.actions.shape) == tuple(out.actions_norm.shape) == (1, 4, 7)
    decoded = proc.decode_actions(out.action_token_ids, unnorm_key=ex["unnorm_key"])
    assert torch.equal(out.actions, decoded["actions"])


def test_random_init_is_sane():
    from spatialvla.configuration_spatialvla import SpatialVLAConfig

    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(SpatialVLAConfig.tiny(use_vision_zoe=False))
    head = model.position_embedding_3d.position_embedding_head
    assert abs(model.spatial_embed_tokens.weight.std().item() - 0.02) < 0.002
    assert abs(model.multi_modal_projector.linear.weight.std().item() - 0.02) < 0.003
    assert model.multi_modal_projector.linear.bias.abs().max() == 0
    bound = 0.01 * (6 / (head[0].in_features + head[0].out_features)) ** 0.5  # xavier-uniform, gain 0.01
    assert head[0].weight.abs().max() <= bound and head[0].bias.abs().max() == 0
    assert torch.equal(head[1].weight, torch.ones_like(head[1].weight))
    assert model.get_input_embeddings().embed_scale.item() == 8.0  # sqrt(64)
    assert model.get_output_embeddings().weight.data_ptr() != model.get_input_embeddings().weight.data_ptr()


_SUBPROCESS_PREDICT = """
import sys
import os
repo = sys.argv[2].rstrip(os.sep)
# drop the repository's source folders, keep the interpreter's own (a virtual environment may live inside it)
env = sys.prefix.rstrip(os.sep) + os.sep
sys.path = [p for p in sys.path
            if p not in ("", ".", repo) and not (p.startswith(repo + os.sep) and not p.startswith(env))]
sys.modules["spatialvla"] = None  # the package must not be needed
import torch
from transformers import AutoModel
model = AutoModel.from_pretrained(sys.argv[1], trust_remote_code=True).eval()
assert model.__class__.__module__.startswith("transformers_modules"), model.__class__.__module__
ids = torch.tensor([[model.config.image_token_index] * 256 + [2, 7, 8, 4]])
k = torch.tensor([[[200.0, 0.0, 112.0], [0.0, 200.0, 112.0], [0.0, 0.0, 1.0]]])
torch.manual_seed(0)
out = model.predict_action(input_ids=ids, pixel_values=torch.rand(1, 3, 224, 224), intrinsic=k,
                           depth=torch.full((1, 1, 224, 224), 1.5))
print(out.action_token_ids.tolist())
"""


def test_saved_folder_loads_through_automodel_in_clean_subprocess(tiny, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    tiny.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["auto_map"] == {
        "AutoConfig": "configuration_spatialvla.SpatialVLAConfig",
        "AutoModel": "modeling_spatialvla.SpatialVLAForConditionalGeneration",
    }
    for name in ("configuration_spatialvla.py", "modeling_spatialvla.py", "ego3d.py"):
        assert (tmp_path / name).exists(), name
    repo = str(Path(__file__).resolve().parents[1])
    proc = subprocess.run(
        [sys.executable, "-c", _SUBPROCESS_PREDICT, str(tmp_path), repo],
        capture_output=True,
        text=True,
        cwd=tmp_path.parent,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    torch.manual_seed(0)
    pixel_values = torch.rand(1, 3, 224, 224)
    ids = torch.tensor([[tiny.config.image_token_index] * 256 + [2, 7, 8, 4]])
    k = torch.tensor([[[200.0, 0.0, 112.0], [0.0, 200.0, 112.0], [0.0, 0.0, 1.0]]])
    ref = tiny.predict_action(
        input_ids=ids, pixel_values=pixel_values, intrinsic=k, depth=torch.full((1, 1, 224, 224), 1.5)
    )
    assert proc.stdout.strip().splitlines()[-1] == str(ref.action_token_ids.tolist())


def test_image_features_and_zoedepth_are_batch_invariant():
    """An image's ZoeDepth depth and image features are the same alone or in a batch of 4 (DESIGN.md section 11)."""
    model = make_tiny_model(use_vision_zoe=True)
    pixels = torch.rand(4, 3, 224, 224, generator=torch.Generator().manual_seed(3))
    K = torch.tensor([[200.0, 0.0, 112.0], [0.0, 180.0, 100.0], [0.0, 0.0, 1.0]]).expand(4, 3, 3)
    with torch.no_grad():
        batch = model.get_image_features(pixels, K)
        feats_batch, depth_batch = batch.pooler_output, batch.depth
        for i in range(4):
            alone = model.get_image_features(pixels[i : i + 1], K[i : i + 1])
            feats, depth = alone.pooler_output, alone.depth
            torch.testing.assert_close(depth, depth_batch[i : i + 1], atol=1e-6, rtol=0)
            torch.testing.assert_close(feats, feats_batch[i : i + 1], atol=1e-6, rtol=0)


def test_seeded_new_model_draws_the_single_class_models_weights(tmp_path):
    """A training run's random init is part of its seed: after the base-model / head split, a seeded new model
    (the shipped recipe's architecture) still has, tensor for tensor, the weights the single-class model drew
    (hashes recorded from that code in tests/fixtures/seeded_init_metaworld.json), under the released names."""
    import hashlib
    import json
    from pathlib import Path

    from safetensors.torch import load_file
    from transformers import set_seed

    from spatialvla import SpatialVLAConfig, SpatialVLAForConditionalGeneration

    root = Path(__file__).resolve().parents[1]
    recorded = json.loads((root / "tests" / "fixtures" / "seeded_init_metaworld.json").read_text())["tensors"]
    set_seed(0)
    model = SpatialVLAForConditionalGeneration(
        SpatialVLAConfig.from_pretrained(root / "examples" / "metaworld_policy")
    )
    model.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "model.safetensors")
    assert sorted(saved) == sorted(recorded)
    drawn = {k: hashlib.sha256(v.contiguous().numpy().tobytes()).hexdigest()[:16] for k, v in saved.items()}
    assert [k for k in recorded if drawn[k] != recorded[k]] == []
