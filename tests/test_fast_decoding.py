"""The fast constrained decoder: token identity with full-vocabulary masking and with ``generate()`` + the
slot logits processor (100 random prompts, causal and prefix masks, Gaussian and linear layouts, ties),
batch invariance, static-cache masks, optional ``torch.compile``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_prompt_batch, make_tiny_model
from transformers import DynamicCache, LogitsProcessorList

from spatialvla import ActionSlotLogitsProcessor
from spatialvla.action_tokenizer import LinearActionTokenizer
from spatialvla.masks_spatialvla import build_attention_masks, static_cache_masks

LAYOUTS = {"gaussian": {}, "linear": {"action_tokenizer": LinearActionTokenizer(256)}}
MODES = ["causal", "prefix"]
SMALL_IMAGE_PX = 56  # 4 x 4 = 16 image tokens: decoding is what is tested here, so keep the vision cheap


def small_image_model(seed: int, **kwargs):
    """The tiny model (tests' sizes, head widened) on 56 x 56 images."""
    from conftest import make_tiny_config

    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    config = make_tiny_config(**kwargs)
    config.vision_config.image_size = SMALL_IMAGE_PX
    torch.manual_seed(seed)
    model = SpatialVLAForConditionalGeneration(config).eval()
    with torch.no_grad():
        model.lm_head.weight.normal_(0.0, 0.5)
    return model


def small_image_prompt(config, n_words: int, seed: int) -> dict:
    """One prompt ``[16 x <image>][<bos>][words][\\n]`` with its 56 x 56 image, depth and intrinsics."""
    rng = np.random.default_rng(seed)
    n_img = (SMALL_IMAGE_PX // config.vision_config.patch_size) ** 2
    words = rng.integers(5, 80, size=n_words).tolist()
    ids = torch.tensor([[config.image_token_index] * n_img + [config.bos_token_id] + words + [4]])
    px = SMALL_IMAGE_PX
    k = torch.tensor([[[50.0, 0.0, px / 2], [0.0, 52.0, px / 2], [0.0, 0.0, 1.0]]])
    return {
        "input_ids": ids,
        "attention_mask": torch.ones_like(ids),
        "pixel_values": torch.from_numpy(rng.random((1, 3, px, px), dtype=np.float32)),
        "intrinsic": k,
        "depth": torch.from_numpy(rng.uniform(0.5, 3.0, size=(1, 1, px, px)).astype(np.float32)),
    }


@pytest.fixture(scope="module", params=list(LAYOUTS))
def model(request):
    return small_image_model(seed=0, **LAYOUTS[request.param])


class attention_mode:
    def __init__(self, model, mode):
        self.model, self.mode = model, mode

    def __enter__(self):
        self.old, self.model.config.attention_mode = self.model.config.attention_mode, self.mode

    def __exit__(self, *exc):
        self.model.config.attention_mode = self.old


def full_vocab_masked_argmax(model, inputs, n_new: int) -> torch.Tensor:
    """Reference: KV-cached forward passes, full-vocabulary logits, ids outside slot ``j % k`` set to -inf."""
    layout = model.action_token_layout
    allowed = layout.allowed_mask(model.config.text_config.vocab_size)
    mask = inputs["attention_mask"]
    out = model(**inputs, cache=DynamicCache(), use_cache=True, logits_to_keep=1)
    tokens = []
    for j in range(n_new):
        logits = out.logits[:, -1].float().masked_fill(~allowed[j % layout.tokens_per_step], float("-inf"))
        tokens.append(logits.argmax(dim=-1))
        mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
        out = model(input_ids=tokens[-1][:, None], attention_mask=mask, cache=out.cache, use_cache=True,
                    logits_to_keep=1)  # fmt: skip
    return torch.stack(tokens, dim=1)


def generate_with_processor(model, inputs, n_new: int) -> torch.Tensor:
    prompt_len = inputs["input_ids"].shape[1]
    constraint = ActionSlotLogitsProcessor(model.action_token_layout, prompt_len)
    out = model.generate(
        **inputs, max_new_tokens=n_new, do_sample=False, logits_processor=LogitsProcessorList([constraint])
    )
    return out[:, prompt_len:]


def _alone(inputs, i):
    n = int(inputs["attention_mask"][i].sum())
    one = {k: v[i : i + 1] for k, v in inputs.items()}
    one["input_ids"], one["attention_mask"] = one["input_ids"][:, -n:], one["attention_mask"][:, -n:]
    return one


def _prompts(config, lengths, seeds):
    """Left-padded prompts of the given text lengths; prompt ``i``'s words, image, depth and intrinsics come
    from ``seeds[i]`` alone, so a prompt is the same whatever batch it is put in."""
    rows = [small_image_prompt(config, int(n), seed=int(s)) for n, s in zip(lengths, seeds)]
    width = max(r["input_ids"].shape[1] for r in rows)
    fill = {"input_ids": config.pad_token_id, "attention_mask": 0}
    out = {}
    for key in rows[0]:
        parts = [r[key] for r in rows]
        if key in fill:
            parts = [torch.cat([torch.full((1, width - v.shape[1]), fill[key]), v], dim=1) for v in parts]
        out[key] = torch.cat(parts)
    return out


@pytest.mark.parametrize("mode", MODES)
def test_fast_path_equals_full_vocab_masking_and_generate_on_100_prompts(model, mode):
    """100 random prompts in 4 left-padded batches: fast == full-vocabulary masked argmax == generate with
    the logits processor, exactly; batch invariance: the same tokens after re-batching the 100 prompts
    with other partners (other padding), and alone for every fifth prompt, up to float32 near-ties."""
    layout = model.action_token_layout
    n_new = layout.tokens_per_step * model.config.action_chunk_size
    lengths = np.random.default_rng(11).integers(1, 20, size=100)
    seeds = 1000 + np.arange(100)
    fast = torch.empty(100, n_new, dtype=torch.long)
    with attention_mode(model, mode):
        for chunk in np.split(np.arange(100), 4):
            inputs = _prompts(model.config, lengths[chunk], seeds[chunk])
            ids = model.predict_action(**inputs).action_token_ids
            assert ids.shape == (25, n_new)
            assert torch.equal(ids, full_vocab_masked_argmax(model, inputs, n_new))
            assert torch.equal(ids, generate_with_processor(model, inputs, n_new))
            layout.check_ids(ids.numpy())  # every token in its slot
            fast[chunk] = ids
            for i in range(0, 25, 5):
                one = _alone(inputs, i)
                assert_same_up_to_near_ties(
                    model, one, model.predict_action(**one).action_token_ids[0], ids[i]
                )
        for chunk in np.split(np.random.default_rng(12).permutation(100), 4):
            inputs = _prompts(model.config, lengths[chunk], seeds[chunk])
            again = model.predict_action(**inputs).action_token_ids
            for row, i in enumerate(chunk):
                assert_same_up_to_near_ties(model, _alone(inputs, row), again[row], fast[i])


NEAR_TIE = 1e-4  # float32 rounding of a different batch / padding moves logits (~10) by ~1e-6


def assert_same_up_to_near_ties(model, prompt: dict, got: torch.Tensor, expected: torch.Tensor) -> None:
    """``got == expected`` (one prompt's chunk), except that they may part at a step whose two best in-slot
    logits are within ``NEAR_TIE``: there the batch composition's float32 rounding decides (a GEMM over
    another batch size rounds differently), which no decoder can make batch invariant."""
    if torch.equal(got, expected):
        return
    j = int((got != expected).nonzero()[0])
    ids = torch.cat([prompt["input_ids"], expected[None, :j]], dim=1)
    with torch.no_grad():
        logits = model(
            **{**prompt, "input_ids": ids, "attention_mask": torch.ones_like(ids)}, logits_to_keep=1
        ).logits
    lo, hi = model.action_token_layout.slot_ranges[j % model.action_token_layout.tokens_per_step]
    best = logits[0, -1, lo:hi].float().topk(2).values
    assert float(best[0] - best[1]) < NEAR_TIE, (j, got.tolist(), expected.tolist(), best.tolist())


@pytest.mark.parametrize("mode", MODES)
def test_ties_resolve_to_the_first_id_on_every_path(mode):
    """Rows that saturate the final-logit softcap tie exactly (+-30.0 whatever the rounding): the whole
    rotation slot, the two gripper tokens and two translation rows. Every path must pick the lowest id."""
    model = make_tiny_model(seed=1)
    layout = model.action_token_layout
    (t_lo, _), (r_lo, r_hi), (g_lo, g_hi) = layout.slot_ranges
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        weight = model.lm_head.weight
        weight[r_lo:r_hi] = 1e4 * torch.randn(weight.shape[1], generator=g)
        weight[g_lo:g_hi] = 1e4 * torch.randn(weight.shape[1], generator=g)
        weight[t_lo + 9] = weight[t_lo + 5] = 1e4 * torch.randn(weight.shape[1], generator=g)
    inputs = make_prompt_batch(
        model.config, np.random.default_rng(2).integers(1, 20, size=20).tolist(), seed=3
    )
    with attention_mode(model, mode):
        fast = model.predict_action(**inputs).action_token_ids
        assert torch.equal(fast, full_vocab_masked_argmax(model, inputs, 12))
        assert torch.equal(fast, generate_with_processor(model, inputs, 12))
    assert (fast[:, 1::3] == r_lo).all() and (fast[:, 2::3] == g_lo).all()
    assert not (fast[:, 0::3] == t_lo + 9).any()  # the later of two tied rows is never chosen
    assert (fast[:, 0::3] == t_lo + 5).any()  # ... while the first one is, where the pair wins


def test_slot_logits_processor_masks_by_position():
    from spatialvla.action_tokenizer import ActionTokenLayout

    layout = ActionTokenLayout.from_slot_sizes((2, 3, 2), 3)
    proc = ActionSlotLogitsProcessor(layout, prompt_length=4)
    scores = torch.zeros(2, 12)
    for n_new, allowed in ((0, [3, 4]), (1, [5, 6, 7]), (2, [8, 9]), (3, [3, 4])):
        out = proc(torch.zeros(2, 4 + n_new, dtype=torch.long), scores)
        assert torch.isfinite(out[0]).nonzero().flatten().tolist() == allowed
    with pytest.raises(ValueError, match="fewer than prompt_length=4"):
        proc(torch.zeros(2, 3, dtype=torch.long), scores)
    with pytest.raises(TypeError, match="ActionTokenLayout"):
        ActionSlotLogitsProcessor([(3, 5)], prompt_length=4)


@pytest.mark.parametrize("mode", MODES)
def test_static_cache_masks_equal_the_dynamic_rule(mode):
    mask = torch.tensor([[0, 0, 1, 1, 1], [1, 1, 1, 1, 1], [0, 1, 1, 1, 1]])
    tt = torch.zeros_like(mask)
    tt[:, -1] = 1  # last prompt token marked as suffix: prefix mode must keep it causal
    prefill, steps = static_cache_masks(mask, 3, mode, torch.float32, tt)
    assert prefill.shape == (3, 1, 5, 5) and steps.shape == (3, 1, 3, 8)
    assert torch.equal(prefill, build_attention_masks(mask, 5, mode, torch.float32, tt)["full_attention"])
    grown = mask
    for j in range(3):
        grown = torch.cat([grown, torch.ones(3, 1, dtype=torch.long)], dim=1)
        ref = build_attention_masks(
            grown, 1, mode, torch.float32, torch.cat([tt, torch.ones(3, j + 1, dtype=torch.long)], 1)
        )
        assert torch.equal(steps[:, :, j : j + 1, : 6 + j], ref["full_attention"])
        assert (steps[:, :, j, 6 + j :] == torch.finfo(torch.float32).min).all()


def test_compiled_decode_step_gives_the_same_tokens(model):
    inputs = _prompts(model.config, [3, 9], [5, 6])
    ref = model.predict_action(**inputs).action_token_ids
    for _ in range(2):  # compiled once, reused
        assert torch.equal(model.predict_action(**inputs, compile={"backend": "eager"}).action_token_ids, ref)
    assert len(model._compiled_decode_steps) == 1


def test_bf16_weights_keep_float32_geometry_and_agree_with_generate():
    model = make_tiny_model(seed=5).to(torch.bfloat16)
    inputs = make_prompt_batch(model.config, [3, 7, 12], seed=6)
    fast = model.predict_action(**inputs).action_token_ids
    model.action_token_layout.check_ids(fast.numpy())
    assert torch.equal(fast, generate_with_processor(model, inputs, 12))
    image = model.get_image_features(inputs["pixel_values"], inputs["intrinsic"], inputs["depth"])
    features, depth = image.pooler_output, image.depth
    assert features.dtype == torch.bfloat16 and depth.dtype == torch.float32


def test_sequences_longer_than_the_sliding_window_fall_back_to_a_dynamic_cache():
    model = make_tiny_model(seed=2)
    model.config.text_config.sliding_window = 200  # < the 256 image tokens: sliding layers see a window
    inputs = make_prompt_batch(model.config, [3, 11], seed=8)
    fast = model.predict_action(**inputs).action_token_ids
    assert torch.equal(fast, full_vocab_masked_argmax(model, inputs, 12))
