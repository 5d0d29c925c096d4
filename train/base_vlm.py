"""Build a SpatialVLA to pre-train from a base VLM: PaliGemma2 (+ ZoeDepth), as in the paper (DESIGN.md section 2, 9).

    model, processor = spatialvla_from_paligemma(
        "paligemma2-3b-pt-224/", action_tokenizer, zoedepth_dir="zoedepth-nyu-kitti/", statistics=stats
    )

Only public transformers APIs: ``PaliGemmaForConditionalGeneration`` / ``ZoeDepthForDepthEstimation``
``from_pretrained`` on local folders, then tensor copies into our model.

Vocabulary layout (decision, = the released tokenizer). A PaliGemma tokenizer holds the Gemma vocabulary,
``<loc>``/``<seg>`` tokens and ``<image>`` as its last token (PaliGemma2: 257152 tokens + ``<image>`` =
id 257152 = ``config.image_token_index``, ``len(tokenizer)`` = 257153). transformers 5 keeps this: the
config's ``image_token_id`` is an alias of ``image_token_index`` and the processor expands ``<image>``
from that same tokenizer id. Its embedding table may have more rows than tokens (PaliGemma2: 257216,
padded to a multiple of 64); those rows belong to no token and are dropped. The ``V`` action tokens
``<ACTION00000>`` .. are appended right after ``<image>``: ``action_token_begin_idx = len(tokenizer)``
(released: 257153..265346) and ``vocab_size = len(tokenizer) + V`` (released 265347).

Weights: vision tower, projector and every decoder tensor are copied; the first ``len(tokenizer)`` rows of
``embed_tokens`` and of ``lm_head`` are copied (PaliGemma ties ``lm_head`` to ``embed_tokens``; SpatialVLA
unties it, so both start equal and train separately). New rows (decision): the action rows of
``lm_head``, of ``embed_tokens`` (never read: action inputs come from ``spatial_embed_tokens``, and the
table is frozen in pre-training) and all of ``spatial_embed_tokens`` start at the mean of the base
embedding rows plus Gaussian noise of ``init_noise`` x the per-dimension std of those rows; the three
tables get the same values (tied start, like PaliGemma's own tied table). This is transformers'
``mean_resizing``: a new token's initial logit is the average token's (a random N(0, 0.02) row would
make the 8194 action logits an arbitrary, hidden-state dependent block, and its input embedding would be
off the scale of the rows the decoder was trained on, Gemma2 multiplying both by sqrt(hidden)); the small
noise breaks the symmetry between the action tokens. The Ego3D MLP keeps the released init (xavier
uniform, gain 0.01, zero biases).

Numerics vs PaliGemma (tested in ``tests/test_base_vlm.py``): transformers 5 PaliGemma inserts the
projector output unscaled into embeddings that Gemma2 already multiplied by sqrt(hidden); our model (the
4.47 numerics the released weights were trained with) divides the projector output by sqrt(hidden) and
multiplies it back. In float32 this is the same to ~1 ulp, so with the Ego3D MLP zeroed the base-vocab
logits agree: ``attention_mode="prefix"`` with PaliGemma's ``token_type_ids`` (bidirectional over
image + prompt, causal over the suffix), and ``"causal"`` with PaliGemma run on an explicitly causal
mask (transformers 5 PaliGemma without ``token_type_ids`` is fully causal). Position ids: PaliGemma
counts ``arange + 1``, ours the attention-mask cumsum: equal without padding (ours stay batch invariant
with left padding). Measured at tiny sizes (hidden 48, so sqrt(hidden) rounds as 48 = sqrt(2304) does):
float32 logits agree to ~3e-7, image rows to ~2e-7 (our rows equal the 4.47 formula
``(proj / sqrt(h)) * sqrt(h)`` bit for bit); in bfloat16 the image rows differ by up to 1 bf16 ulp and the
logits by ~1e-2, so bf16 parity is with the released 4.47 numerics, not with transformers 5 PaliGemma.
One mask difference remains, only past the sliding window (4096 at the released sizes, sequences are
~270 tokens): in ``prefix`` mode transformers 5 lets a prefix token see the whole prefix on the sliding
layers, our masks (the 4.47 Gemma2 rule) also cut the prefix's far past there; causal masks agree.

Memory: the converter holds PaliGemma and the new model at once in float32 (~12 + ~16 GB at 3B/4B).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch
from tokenizers import AddedToken
from transformers import (
    Gemma2Config,
    PaliGemmaForConditionalGeneration,
    PreTrainedTokenizerFast,
    SiglipImageProcessorPil,
    SiglipVisionConfig,
    ZoeDepthForDepthEstimation,
)

from ..action_tokenizer import SpatialActionTokenizer
from ..configuration_spatialvla import SpatialVLAConfig
from ..conventions import ACTION_TOKEN_FORMAT, IMAGE_TOKEN
from ..modeling_spatialvla import SpatialVLAForConditionalGeneration
from ..processing_spatialvla import SpatialVLAProcessor

__all__ = ["spatialvla_from_paligemma", "load_base_tokenizer", "add_action_tokens", "new_row_values"]


def load_base_tokenizer(path: str | os.PathLike) -> PreTrainedTokenizerFast:
    """The base VLM's ``tokenizer.json`` verbatim (see ``processing_spatialvla`` for why not AutoTokenizer)."""
    return SpatialVLAProcessor._load_verbatim_tokenizer(path, {})


def add_action_tokens(tokenizer, num_action_tokens: int) -> int:
    """Append ``<ACTION00000>`` .. as special added tokens; returns the first id (validated contiguous)."""
    names = [ACTION_TOKEN_FORMAT.format(i) for i in range(num_action_tokens)]
    vocab = tokenizer.get_vocab()
    clash = [n for n in names if n in vocab]
    if clash:
        raise ValueError(f"the base tokenizer already holds action tokens (e.g. {clash[0]})")
    begin = len(tokenizer)
    tokens = [AddedToken(n, special=True, normalized=False, lstrip=False, rstrip=False) for n in names]
    added = tokenizer.add_tokens(tokens, special_tokens=True)
    ids = tokenizer.convert_tokens_to_ids(names)
    if added != num_action_tokens or ids != list(range(begin, begin + num_action_tokens)):
        raise RuntimeError(
            f"action tokens did not get the contiguous ids {begin}..{begin + num_action_tokens - 1}"
        )
    return begin


def new_row_values(base_rows: torch.Tensor, n: int, noise: float, generator: torch.Generator) -> torch.Tensor:
    """``n`` rows = mean of ``base_rows`` + N(0, (noise * per-dim std)^2), float32."""
    base = base_rows.detach().to(torch.float32)
    mean, std = base.mean(0), base.std(0)
    z = torch.randn(n, base.shape[1], generator=generator, dtype=torch.float32)
    return mean[None] + noise * std[None] * z


def _image_processor(paligemma_dir, image_size: int) -> SiglipImageProcessorPil:
    """SigLIP preprocessing of the base VLM (size, bicubic) without normalisation (it is in the model)."""
    from transformers import AutoImageProcessor

    try:
        base = AutoImageProcessor.from_pretrained(paligemma_dir, backend="pil")
    except (OSError, KeyError, ValueError):  # a folder without an image processor: SigLIP defaults
        base = None
    resample = 3
    if base is not None:
        mean, std = list(base.image_mean or [0.5] * 3), list(base.image_std or [0.5] * 3)
        if any(abs(m - 0.5) > 1e-6 for m in mean) or any(abs(s - 0.5) > 1e-6 for s in std):
            raise ValueError(f"SpatialVLA normalises with mean = std = 0.5; the base VLM uses {mean} / {std}")
        resample = getattr(base, "resample", None) or 3
    return SiglipImageProcessorPil(
        do_resize=True,
        size={"height": image_size, "width": image_size},
        resample=resample,
        do_rescale=True,
        rescale_factor=1 / 255,
        do_normalize=False,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )


@torch.no_grad()
def spatialvla_from_paligemma(
    paligemma_dir: str | os.PathLike,
    action_tokenizer: SpatialActionTokenizer,
    zoedepth_dir: str | os.PathLike | None = None,
    statistics: Mapping | None = None,
    intrinsic_config: Mapping | None = None,
    *,
    action_chunk_size: int = 4,
    attention_mode: str = "causal",
    min_sigma: float = 0.0,
    init_noise: float = 0.01,
    seed: int = 0,
    **config_kwargs,
) -> tuple[SpatialVLAForConditionalGeneration, SpatialVLAProcessor]:
    """SpatialVLA (float32) + processor from a local PaliGemma(2) folder and optionally a ZoeDepth folder.

    Args:
        paligemma_dir: a transformers-5 ``PaliGemmaForConditionalGeneration`` folder (weights, config,
            ``tokenizer.json``, optionally the image processor). Its text model must be Gemma2.
        action_tokenizer: the action grids (``vocab_size`` = V new tokens, ``slot_ranges``, ``bin_policy``).
        zoedepth_dir: a ``ZoeDepthForDepthEstimation`` folder (``zoedepth-nyu-kitti``); None = no depth
            model (``use_vision_zoe=False``: training then needs sensor depth).
        statistics: ``{dataset_key: {"action": {...}}}`` for the processor.
        intrinsic_config: processor cameras; default one ``"default"`` camera (f = image size, centred).
        action_chunk_size, attention_mode: SpatialVLA config / processor fields.
        min_sigma: sigma floor the grids were fitted with (stored in the processor).
        init_noise: noise scale of the new rows (see the module docstring); ``seed`` seeds it.
        config_kwargs: further ``SpatialVLAConfig`` fields (``ego3d_patch_reso``, ``n_freqs``, ...).

    Returns:
        ``(model, processor)``; the depth model is frozen, everything else trainable.
    """
    pg = PaliGemmaForConditionalGeneration.from_pretrained(paligemma_dir, dtype=torch.float32)
    pg_cfg = pg.config
    if pg_cfg.text_config.model_type != "gemma2":
        raise ValueError(
            f"SpatialVLA needs a Gemma2 text model (PaliGemma2); got {pg_cfg.text_config.model_type}"
        )
    tokenizer = load_base_tokenizer(paligemma_dir)
    base_vocab = len(tokenizer)
    image_id = tokenizer.convert_tokens_to_ids(IMAGE_TOKEN)
    if image_id != pg_cfg.image_token_index or image_id != base_vocab - 1:
        raise ValueError(
            f"expected <image> as the last base token with id = config.image_token_index "
            f"({pg_cfg.image_token_index}); tokenizer: id {image_id}, {base_vocab} tokens"
        )
    pg_embed = pg.get_input_embeddings().weight
    if pg_embed.shape[0] < base_vocab:
        raise ValueError(f"embedding has {pg_embed.shape[0]} rows for {base_vocab} tokens")
    n_action = int(action_tokenizer.vocab_size)
    begin = add_action_tokens(tokenizer, n_action)
    vocab = base_vocab + n_action

    text = pg_cfg.text_config.to_dict()
    text.update(vocab_size=vocab, tie_word_embeddings=False, use_bidirectional_attention=None)
    vision = pg_cfg.vision_config.to_dict()
    vision.update(projection_dim=pg_cfg.projection_dim)
    zoe = ZoeDepthForDepthEstimation.from_pretrained(zoedepth_dir) if zoedepth_dir is not None else None
    config = SpatialVLAConfig(
        text_config=Gemma2Config.from_dict(text),
        vision_config=SiglipVisionConfig.from_dict(vision),
        vision_zoe_config=zoe.config if zoe is not None else None,
        use_vision_zoe=zoe is not None,
        vocab_size=vocab,
        image_token_index=image_id,
        action_token_begin_idx=begin,
        spatial_token_num=n_action,
        action_slot_sizes=[hi - lo for lo, hi in action_tokenizer.slot_ranges],
        projection_dim=pg_cfg.projection_dim,
        hidden_size=pg_cfg.text_config.hidden_size,
        action_chunk_size=action_chunk_size,
        attention_mode=attention_mode,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
        **config_kwargs,
    )
    model = SpatialVLAForConditionalGeneration(config).to(torch.float32)

    model.vision_tower.load_state_dict(pg.model.vision_tower.state_dict())
    model.multi_modal_projector.load_state_dict(pg.model.multi_modal_projector.state_dict())
    decoder = {
        k: v for k, v in pg.model.language_model.state_dict().items() if not k.startswith("embed_tokens.")
    }
    missing, unexpected = model.model.language_model.load_state_dict(decoder, strict=False)
    if unexpected or set(missing) != {"embed_tokens.weight"}:
        raise RuntimeError(f"decoder weights do not match: missing {missing}, unexpected {unexpected}")
    gen = torch.Generator().manual_seed(seed)
    new_rows = new_row_values(pg_embed[:base_vocab], n_action, init_noise, gen)
    embed = model.get_input_embeddings().weight
    embed[:base_vocab] = pg_embed[:base_vocab]
    embed[base_vocab:] = new_rows
    lm_head = model.get_output_embeddings().weight
    lm_head[:base_vocab] = pg.lm_head.weight[:base_vocab]  # = embed_tokens (tied in PaliGemma)
    lm_head[base_vocab:] = new_rows
    model.spatial_embed_tokens.weight.copy_(new_rows)
    if zoe is not None:
        model.vision_zoe_model.load_state_dict(zoe.state_dict())
    model.freeze_depth_model()
    del pg, zoe

    image_size = int(config.vision_config.image_size)
    image_processor = _image_processor(paligemma_dir, image_size)
    image_processor.image_seq_length = (image_size // config.vision_config.patch_size) ** 2
    if intrinsic_config is None:
        c = image_size / 2
        k = [[float(image_size), 0.0, c], [0.0, float(image_size), c], [0.0, 0.0, 1.0]]
        intrinsic_config = {"default": {"intrinsic": k, "height": image_size, "width": image_size}}
    processor = SpatialVLAProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        statistics=dict(statistics or {}),
        bin_policy=action_tokenizer.bin_policy,
        intrinsic_config=dict(intrinsic_config),
        action_config=dict(action_tokenizer.action_config),
        action_chunk_size=action_chunk_size,
        min_sigma=min_sigma,
    )
    if processor.action_token_begin_idx != begin:
        raise RuntimeError("processor and model disagree on the first action token id")
    return model, processor
