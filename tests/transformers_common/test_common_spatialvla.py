"""transformers' own common tests (``ModelTesterMixin``, ``ConfigTester``, ``ProcessorTesterMixin``) on SpatialVLA.

The mixins come from the installed transformers version's source distribution, which
``scripts/transformers_common_tests.py`` downloads and extracts; it then runs this module with
``SPATIALVLA_TRANSFORMERS_TESTS`` set to the folder holding the extracted ``tests/`` package. Without that
variable (the normal test suite) the module is skipped.

Everything is tiny and local: a 28 x 28 image (patch 14: 4 ``<image>`` tokens), a 2-layer Gemma2 of width 64,
a 2-layer SigLIP of width 32, sensor depth, without (``SpatialVLAModelTest``) or with the tiny ZoeDepth model of
the released layout (``SpatialVLAZoeDepthModelTest``), the tiny tokenizer of ``tiny_tokenizer.py`` and a processor built
from local components (no Hub checkpoint). What this module adapts, and why:

* :func:`register_as_library_model`: the mixin chooses some checks by transformers' own name tables of
  in-library models; SpatialVLA is entered there, so those checks run instead of passing vacuously;
* ``additional_model_inputs`` / ``_image_features_prepare_config_and_inputs`` (the mixin's hooks): every forward
  with pixels also takes the camera ``intrinsic`` and ``depth``;
* ``test_generation_tester_mixin_inheritance`` is skipped: the sdist ships no ``tests/generation``, so the
  ``GenerationTesterMixin`` tests cannot be taken from it (the script's stand-in only provides the name).
"""

from __future__ import annotations

import copy
import os
import sys
import unittest
from pathlib import Path

import pytest

ENV_VAR = "SPATIALVLA_TRANSFORMERS_TESTS"
_SOURCE = os.environ.get(ENV_VAR)
if not _SOURCE:
    pytest.skip(
        f"{ENV_VAR} is not set: run scripts/transformers_common_tests.py (it extracts transformers' common "
        "tests from the installed version's sdist and points this variable at them)",
        allow_module_level=True,
    )
if not (Path(_SOURCE) / "tests" / "test_modeling_common.py").is_file():
    raise FileNotFoundError(
        f"{ENV_VAR}={_SOURCE} holds no tests/test_modeling_common.py (an extracted sdist)"
    )
sys.path.insert(0, _SOURCE)

import tests as _hf_tests  # noqa: E402  (the extracted transformers tests package)

if Path(_hf_tests.__file__).resolve().parent != (Path(_SOURCE) / "tests").resolve():
    raise ImportError(f"'tests' resolved to {_hf_tests.__file__}, not the extracted sdist under {_SOURCE}")

import torch  # noqa: E402
from tests.test_configuration_common import ConfigTester  # noqa: E402
from tests.test_modeling_common import ModelTesterMixin, ids_tensor  # noqa: E402
from tests.test_processing_common import ProcessorTesterMixin  # noqa: E402
from transformers.testing_utils import torch_device  # noqa: E402

import spatialvla.modeling_spatialvla as modeling  # noqa: E402
from spatialvla.action_tokenizer import SpatialActionTokenizer  # noqa: E402
from spatialvla.configuration_spatialvla import SpatialVLAConfig  # noqa: E402
from spatialvla.processing_spatialvla import SpatialVLAProcessor  # noqa: E402
from spatialvla.tiny_tokenizer import TINY_BINS as BINS  # noqa: E402
from spatialvla.tiny_tokenizer import TINY_STATISTICS as STATS  # noqa: E402
from spatialvla.tiny_tokenizer import build_tiny_processor  # noqa: E402


def register_as_library_model() -> None:
    """Put SpatialVLA where the mixin looks up an in-library model's task.

    Several ``ModelTesterMixin`` tests pick what they check from transformers' name tables (``labels`` for an
    image-text-to-text head, ``inputs_embeds`` parity for a base model, the causal-LM loss check, ``torch.save``
    through ``MODEL_MAPPING``); a ``trust_remote_code`` model is in none of them, so those tests would pass
    without checking anything. The config / model classes are registered with the public ``register`` of the
    auto classes, and the class names added to the two name tables the mixin reads.
    """
    from transformers import AutoConfig, AutoModel, AutoModelForImageTextToText
    from transformers.models.auto import modeling_auto

    try:
        AutoConfig.register("spatialvla", SpatialVLAConfig)
    except ValueError:  # already registered in this process
        pass
    classes = {c.__name__: c for c in _model_classes()}
    for auto_cls, name, table in (
        (AutoModel, "SpatialVLAModel", modeling_auto.MODEL_MAPPING_NAMES),
        (AutoModelForImageTextToText, "SpatialVLAForConditionalGeneration",
         modeling_auto.MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES),
    ):  # fmt: skip
        if name not in classes:
            continue
        try:
            auto_cls.register(SpatialVLAConfig, classes[name])
        except ValueError:  # already registered
            pass
        table.setdefault("spatialvla", name)


IMAGE_SIZE_PX = 28
PATCH_SIZE_PX = 14
NUM_IMAGE_TOKENS = (IMAGE_SIZE_PX // PATCH_SIZE_PX) ** 2
TEXT_MAX_POSITIONS = 128


def _model_classes() -> tuple[type, ...]:
    """The base model (when the library defines one) and the conditional-generation head."""
    names = ("SpatialVLAModel", "SpatialVLAForConditionalGeneration")
    return tuple(getattr(modeling, n) for n in names if hasattr(modeling, n))


def tiny_common_config(use_vision_zoe: bool = False, **kwargs) -> SpatialVLAConfig:
    """``SpatialVLAConfig.tiny`` at a 28 x 28 input (4 image tokens per sample); sensor depth by default,
    ``use_vision_zoe=True`` for the released layout with the (tiny) ZoeDepth model."""
    config = SpatialVLAConfig.tiny(use_vision_zoe=use_vision_zoe, **kwargs)
    config.vision_config.image_size = IMAGE_SIZE_PX
    config.vision_config.patch_size = PATCH_SIZE_PX
    config.text_config.num_image_tokens = NUM_IMAGE_TOKENS
    # the RoPE tests run a text-only forward 1.5 x this long (the released 8192 would be 12k tokens on CPU)
    config.text_config.max_position_embeddings = TEXT_MAX_POSITIONS
    return config


register_as_library_model()


class SpatialVLAModelTester:
    """Config and inputs for ``ModelTesterMixin``: ``[<image> x 4][<bos>][7 text or action ids]``, batch 7
    (the batch the eager-vs-sdpa tests use: they pad a smaller one with random rows, which would have image
    features but no ``<image>`` tokens and an invalid camera).

    Inputs: ``input_ids`` / ``attention_mask`` (B, L); ``pixel_values`` (B, 3, 28, 28) in [0, 1]; ``intrinsic``
    (B, 3, 3) at the 28 x 28 input; ``depth`` (B, 1, 28, 28) metres.
    """

    def __init__(self, parent, batch_size: int = 7, text_length: int = 8, use_vision_zoe: bool = False):
        self.parent = parent
        self.batch_size = batch_size
        self.text_length = text_length
        self.use_vision_zoe = use_vision_zoe
        config = self.get_config()
        self.text_config = config.text_config.to_dict()
        self.vision_config = config.vision_config.to_dict()
        self.num_hidden_layers = config.text_config.num_hidden_layers
        self.hidden_size = config.text_config.hidden_size
        self.num_attention_heads = config.text_config.num_attention_heads
        self.vocab_size = config.text_config.vocab_size
        self.image_size = IMAGE_SIZE_PX
        self.patch_size = PATCH_SIZE_PX
        self.num_channels = 3
        self.seq_length = NUM_IMAGE_TOKENS + text_length
        self.encoder_seq_length = self.seq_length
        self.is_training = True

    def get_config(self) -> SpatialVLAConfig:
        return tiny_common_config(use_vision_zoe=self.use_vision_zoe)

    def prepare_config_and_inputs_for_common(self):
        config = self.get_config()
        b = self.batch_size
        # ids 5.. (past <pad>/<eos>/<bos>/<unk>/<mask>), never <image>; action ids are valid inputs too
        ids = ids_tensor([b, self.seq_length], config.vocab_size - 5) + 5
        ids[ids == config.image_token_index] = 5
        ids[:, :NUM_IMAGE_TOKENS] = config.image_token_index
        ids[:, NUM_IMAGE_TOKENS] = config.bos_token_id
        k = torch.tensor([[28.0, 0.0, 14.0], [0.0, 28.0, 14.0], [0.0, 0.0, 1.0]])
        gen = torch.Generator().manual_seed(0)
        inputs = {
            "input_ids": ids.to(torch_device),
            "attention_mask": torch.ones_like(ids).to(torch_device),
            "pixel_values": torch.rand(b, 3, IMAGE_SIZE_PX, IMAGE_SIZE_PX, generator=gen).to(torch_device),
            "intrinsic": k.expand(b, 3, 3).clone().to(torch_device),
            # sensor depth also with ZoeDepth: its BEiT pads the input by 31 px (reflect), so it needs >= 32 px
            "depth": (0.5 + 2.5 * torch.rand(b, 1, IMAGE_SIZE_PX, IMAGE_SIZE_PX, generator=gen)).to(
                torch_device
            ),
        }
        return config, inputs


class SpatialVLAModelTest(ModelTesterMixin, unittest.TestCase):
    """``ModelTesterMixin`` on the SpatialVLA classes (``_is_composite``: three sub-configs)."""

    all_model_classes = _model_classes()
    _is_composite = True
    #: the image-side inputs every forward with pixels needs (the mixin's documented hook for extra inputs)
    additional_model_inputs = ["pixel_values", "intrinsic", "depth"]

    def setUp(self):
        self.model_tester = SpatialVLAModelTester(self)

    def _image_features_prepare_config_and_inputs(self):
        """The mixin keeps the keys naming "pixel" / "image"; SpatialVLA's image features also need the camera
        (``intrinsic``) and ``depth`` (Ego3D back-projects the patches with them)."""
        config, inputs = self.model_tester.prepare_config_and_inputs_for_common()
        return config, {k: inputs[k] for k in ("pixel_values", "intrinsic", "depth") if k in inputs}

    @unittest.skip(
        reason="the sdist ships no tests/generation: GenerationTesterMixin cannot be taken from it"
    )
    def test_generation_tester_mixin_inheritance(self):
        pass


class SpatialVLAZoeDepthModelTest(SpatialVLAModelTest):
    """The same tests on the released layout, with the (tiny, frozen) ZoeDepth model and its weight renames;
    depth is still given (ZoeDepth cannot run on a 28 x 28 input)."""

    def setUp(self):
        self.model_tester = SpatialVLAModelTester(self, use_vision_zoe=True)


def _config_checks() -> list[str]:
    """ConfigTester's checks, in its own ``run_common_tests`` order."""
    return [n for n in vars(ConfigTester) if n.startswith(("create_and_test_", "check_"))]


class SpatialVLAConfigTest(unittest.TestCase):
    """Each ``ConfigTester`` check as its own test (``run_common_tests`` runs them all in one)."""

    #: scalar SpatialVLAConfig arguments ConfigTester passes and reads back (JSON, save / load)
    config_kwargs = {"action_chunk_size": 2, "n_freqs": 4, "attention_mode": "prefix"}

    def setUp(self):
        # ConfigTester reads parent.model_tester.get_config() (the non-default config it reloads)
        self.model_tester = SpatialVLAModelTester(self)
        self.config_tester = ConfigTester(
            self, config_class=SpatialVLAConfig, has_text_modality=False, **copy.deepcopy(self.config_kwargs)
        )


def _add_config_check(name: str) -> None:
    def test(self):
        getattr(self.config_tester, name)()

    test.__name__ = f"test_{name}"
    setattr(SpatialVLAConfigTest, test.__name__, test)


for _name in _config_checks():
    _add_config_check(_name)


_PROCESSOR_CACHE: dict[str, SpatialVLAProcessor] = {}


def tiny_processor() -> SpatialVLAProcessor:
    """``build_tiny_processor`` at 28 x 28 (4 image tokens, 130 action tokens), built once."""
    if "p" not in _PROCESSOR_CACHE:
        grids = SpatialActionTokenizer.uniform(BINS)
        _PROCESSOR_CACHE["p"] = build_tiny_processor(
            grids, STATS, image_size=IMAGE_SIZE_PX, patch_size=PATCH_SIZE_PX
        )
    return _PROCESSOR_CACHE["p"]


class SpatialVLAProcessorTest(ProcessorTesterMixin, unittest.TestCase):
    """``ProcessorTesterMixin`` on a processor saved from local components (no Hub checkpoint)."""

    processor_class = SpatialVLAProcessor

    @classmethod
    def _setup_tokenizer(cls):
        return copy.deepcopy(tiny_processor().tokenizer)

    @classmethod
    def _setup_image_processor(cls):
        return copy.deepcopy(tiny_processor().image_processor)

    @staticmethod
    def prepare_processor_dict():
        p = tiny_processor()
        return {
            "statistics": copy.deepcopy(p.statistics),
            "bin_policy": copy.deepcopy(p.bin_policy),
            "intrinsic_config": copy.deepcopy(p.intrinsic_config),
            "action_config": copy.deepcopy(p.action_config),
            "action_chunk_size": p.action_chunk_size,
        }
