"""A local tokenizer in the PaliGemma special-token layout, for tests and demos (no Hub access).

The general id layout (``<image>`` last in the base vocabulary, action tokens after it) is the "Token layout"
section of docs/ARCHITECTURE.md; this tokenizer's own base vocabulary is:

Layout of ``build_tiny_tokenizer(words, num_action_tokens=V)`` (ids):

====================  ==========================================================
0, 1, 2, 3            ``<pad>``, ``<eos>``, ``<bos>``, ``<unk>``
4                     ``"\\n"`` (its own token, never swallowed by the pre-tokenizer)
5 .. 4+W              the ``W`` words, in the order given
next 1024             ``<loc0000>`` .. ``<loc1023>``
next 128              ``<seg000>`` .. ``<seg127>``
next 1                ``<image>`` (= the base vocabulary size - 1)
next V                ``<ACTION00000>`` .. ``<ACTION{V-1:05d}>`` (contiguous)
====================  ==========================================================

With the default words and ``num_action_tokens=130`` this is exactly the tokenizer of the
``official_a`` fixture (vocabulary 1369: words 5-85, ``<loc>`` 86-1109, ``<seg>`` 1110-1237,
``<image>`` 1238, actions 1239-1368). ``W`` counts the words after ``normalise_words``. Text is split on whitespace and punctuation (``\\w+|[^\\w\\s]+``);
a word outside the vocabulary maps to ``<unk>``; the text is not lower-cased by the tokenizer.
"""

from __future__ import annotations

from collections.abc import Sequence

from tokenizers import AddedToken, Tokenizer, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from .conventions import BOS_TOKEN, EOS_TOKEN, IMAGE_TOKEN, PAD_TOKEN, UNK_TOKEN, action_token

#: ids 0..3, in PaliGemma's order
SPECIAL_TOKENS = (PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN)
NEWLINE = "\n"
NUM_LOC_TOKENS = 1024
NUM_SEG_TOKENS = 128
#: the action grid sizes of the ``official_a`` fixture and the tiny configs: 130 action tokens (4 x 8 x 2
#: translation, 4 x 4 x 4 rotation, 2 gripper); ``SpatialActionTokenizer.uniform(TINY_BINS)`` in tests
TINY_BINS = {
    "translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2},
    "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4},
    "gripper": 2,
}
#: statistics of one dataset ``"robot"`` whose actions are already in [-1, 1] (the gripper not normalised)
TINY_STATISTICS = {"robot": {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}}}

#: The 81 words (incl. "." and ",") of the ``official_a`` fixture tokenizer, ids 5..85.
DEFAULT_WORDS = (
    ". , put pick place the a an red green blue yellow orange purple white black silver pink cube block "
    "plate bowl cup pot pan on in into onto near next to of from up down left right top bottom middle move "
    "open close drawer carrot eggplant banana apple corn basket spoon fork knife towel cloth sponge button "
    "lift push pull slide turn flip stack knock over it and then object can bottle lid table sink microwave "
    "cabinet small large coke"
).split()


def normalise_words(words: Sequence[str]) -> list[str]:
    """Split words the way the tokenizer splits text (``\\w+|[^\\w\\s]+``) and drop repeats, keeping order.

    ``"don't"`` -> ``["don", "'", "t"]``, ``"cube."`` -> ``["cube", "."]``: a vocabulary entry that the
    pre-tokenizer would split could never be produced, so its pieces are stored instead. For the default
    words (and any list of plain, distinct words) this is the identity.
    """
    splitter = pre_tokenizers.Whitespace()
    pieces = (piece for w in words for piece, _ in splitter.pre_tokenize_str(str(w)))
    return list(dict.fromkeys(pieces))


def _base_vocab(words: Sequence[str]) -> dict[str, int]:
    """Vocabulary of the WordLevel model: specials, newline, words, loc, seg, image -> id."""
    tokens = list(SPECIAL_TOKENS) + [NEWLINE] + list(words)
    tokens += [f"<loc{i:04d}>" for i in range(NUM_LOC_TOKENS)]
    tokens += [f"<seg{i:03d}>" for i in range(NUM_SEG_TOKENS)]
    tokens.append(IMAGE_TOKEN)
    if len(set(tokens)) != len(tokens):  # cannot happen after normalise_words; kept as a guard
        raise ValueError("duplicate tokens in the vocabulary")
    return {t: i for i, t in enumerate(tokens)}


def _added_tokens(num_action_tokens: int) -> tuple[list[AddedToken], list[AddedToken]]:
    """(special, non-special) added tokens with the flags of the released tokenizer files."""

    def special(t):
        return AddedToken(t, special=True, normalized=False, lstrip=False, rstrip=False, single_word=False)

    def plain(t, normalized):
        return AddedToken(
            t, special=False, normalized=normalized, lstrip=False, rstrip=False, single_word=False
        )

    specials = [special(t) for t in SPECIAL_TOKENS]
    plain_tokens = [plain(NEWLINE, False)]
    plain_tokens += [plain(f"<loc{i:04d}>", True) for i in range(NUM_LOC_TOKENS)]
    plain_tokens += [plain(f"<seg{i:03d}>", True) for i in range(NUM_SEG_TOKENS)]
    late_specials = [special(IMAGE_TOKEN)] + [special(action_token(i)) for i in range(num_action_tokens)]
    return specials, plain_tokens + late_specials


def build_backend_tokenizer(words: Sequence[str] = DEFAULT_WORDS, num_action_tokens: int = 130) -> Tokenizer:
    """The raw ``tokenizers.Tokenizer`` (WordLevel + Whitespace pre-tokenizer) of the layout above."""
    if num_action_tokens < 0:
        raise ValueError(f"num_action_tokens must be >= 0, got {num_action_tokens}")
    vocab = _base_vocab(normalise_words(words))
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    specials, others = _added_tokens(num_action_tokens)
    tok.add_special_tokens(specials)
    # add_tokens keeps each token's own `special` flag; existing vocab entries keep their ids
    tok.add_tokens(others)
    expected = len(vocab) + num_action_tokens
    if tok.get_vocab_size(with_added_tokens=True) != expected:
        raise RuntimeError(f"tiny tokenizer has {tok.get_vocab_size(True)} tokens, expected {expected}")
    return tok


def build_tiny_tokenizer(
    words: Sequence[str] = DEFAULT_WORDS,
    num_action_tokens: int = 130,
    padding_side: str = "left",
    model_max_length: int = 4096,
) -> PreTrainedTokenizerFast:
    """A transformers fast tokenizer in the PaliGemma special-token layout (see module docstring).

    Args:
        words: vocabulary words (ids 5.., in order); punctuation such as "." and "," are words too.
            Words are split like text and repeats dropped (see ``normalise_words``), so any list of
            instructions' words can be passed.
        num_action_tokens: number V of ``<ACTIONxxxxx>`` tokens appended at the end.
        padding_side: "left" (batched generation) or "right".
        model_max_length: stored in the tokenizer config.

    Returns:
        A ``PreTrainedTokenizerFast`` (v5: ``TokenizersBackend``) that adds no special tokens by itself
        (the processor writes ``<bos>``); ``len(tok) == 5 + len(words) + 1024 + 128 + 1 + V``. It saves with
        ``save_pretrained`` and loads back with ``AutoTokenizer.from_pretrained``.
    """
    backend = build_backend_tokenizer(words, num_action_tokens)
    return PreTrainedTokenizerFast(
        tokenizer_object=backend,
        bos_token="<bos>",
        eos_token="<eos>",
        pad_token="<pad>",
        unk_token="<unk>",
        extra_special_tokens=[IMAGE_TOKEN],
        padding_side=padding_side,
        model_max_length=model_max_length,
        clean_up_tokenization_spaces=False,
    )


def build_tiny_processor(
    action_tokenizer,
    statistics: dict,
    words: Sequence[str] = DEFAULT_WORDS,
    intrinsic_config: dict | None = None,
    action_chunk_size: int = 4,
    image_size: int = 224,
    patch_size: int = 14,
    **processor_kwargs,
):
    """A ready ``SpatialVLAProcessor`` around a tiny tokenizer, for tests and demos.

    Args:
        action_tokenizer: a ``SpatialActionTokenizer`` or ``LinearActionTokenizer`` (its ``bin_policy`` and
            ``action_config`` are stored).
        statistics: ``{dataset_key: {"action": {"q01", "q99", "mask", ...}, ...}}``.
        words: tokenizer vocabulary words.
        intrinsic_config: ``{key: {"intrinsic": 3x3, "height": H, "width": W}}``; default: one
            ``"default"`` camera (fx = fy = 224, centred principal point) at ``image_size``.
        action_chunk_size: T.
        image_size: model input size (SigLIP 224).
        patch_size: vision patch size (sets the number of ``<image>`` tokens, ``(image_size // patch_size)**2``).
        processor_kwargs: further ``SpatialVLAProcessor`` arguments (``num_obs_steps``, ``min_sigma``, ...).
    """
    from transformers import SiglipImageProcessorPil

    from .processing_spatialvla import SpatialVLAProcessor

    tokenizer = build_tiny_tokenizer(words, num_action_tokens=action_tokenizer.vocab_size)
    image_processor = SiglipImageProcessorPil(
        do_resize=True,
        size={"height": image_size, "width": image_size},
        resample=3,
        do_rescale=True,
        rescale_factor=1 / 255,
        do_normalize=False,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )
    image_processor.image_seq_length = (image_size // patch_size) ** 2
    if intrinsic_config is None:
        c = image_size / 2
        k = [[float(image_size), 0.0, c], [0.0, float(image_size), c], [0.0, 0.0, 1.0]]
        intrinsic_config = {"default": {"intrinsic": k, "height": image_size, "width": image_size}}
    action_config = dict(action_tokenizer.action_config)  # grids: num_bins + use_spherical; linear: num_bins
    return SpatialVLAProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        statistics=statistics,
        bin_policy=action_tokenizer.bin_policy,
        intrinsic_config=intrinsic_config,
        action_config=action_config,
        action_chunk_size=action_chunk_size,
        **processor_kwargs,
    )
