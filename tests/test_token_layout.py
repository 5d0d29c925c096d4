"""One action-token layout (``ActionTokenLayout``): the object, config / processor agreement, load-time
behaviour of older checkpoints, trainer metrics, and the linear 7-token baseline end to end."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch
from conftest import FIXTURE_CHECKPOINT, make_prompt_batch, make_tiny_model, requires_fixture

from spatialvla.action_tokenizer import LinearActionTokenizer, SpatialActionTokenizer, build_action_tokenizer
from spatialvla.configuration_spatialvla import SpatialVLAConfig
from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration
from spatialvla.tiny_tokenizer import TINY_BINS
from spatialvla.token_layout import ActionTokenizer, ActionTokenLayout, check_token_layout

STATS = {
    "robot_a": {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}},
    "robot_b": {"action": {"q01": [0.0] * 7, "q99": [2.0] * 7, "mask": [True] * 6 + [False]}},
}


def _grid_processor():
    from spatialvla.tiny_tokenizer import build_tiny_processor

    return build_tiny_processor(SpatialActionTokenizer.uniform(TINY_BINS), STATS)  # actions at 1239..1368


# ---------------------------------------------------------------------------------------------- the object
def test_layout_of_both_tokenizers():
    grids = SpatialActionTokenizer.uniform(TINY_BINS).token_layout(1239)
    assert grids.slot_names == ("translation", "rotation", "gripper") and grids.tokens_per_step == 3
    assert grids.slot_ranges == ((1239, 1303), (1303, 1367), (1367, 1369)) and grids.id_span == (1239, 1369)
    linear = LinearActionTokenizer(256).token_layout(1239)
    assert linear.tokens_per_step == 7 and set(linear.slot_ranges) == {(1239, 1495)}
    assert linear.slot_names == ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
    for layout in (grids, linear):
        assert ActionTokenLayout.from_dict(json.loads(json.dumps(layout.to_dict()))) == layout
    assert ActionTokenLayout.released_split(8194, 257153).slot_sizes == (4096, 4096, 2)
    assert ActionTokenLayout.from_slot_sizes((64, 64, 2), 1239) == grids


@pytest.mark.parametrize(
    ("names", "ranges", "message"),
    [
        (("a", "b"), ((0, 5), (3, 8)), r"slots 'a' \(0, 5\) and 'b' \(3, 8\) overlap partially"),
        (("a",), ((0, 5), (5, 8)), r"got 1 slot_names \['a'\] for 2 slot_ranges"),
        (("a", "a"), ((0, 5), (5, 8)), "unique"),
        (("a",), ((5, 5),), r"slot_ranges\[0\] must satisfy 0 <= lo < hi, got \(5, 5\)"),
        ((), (), "at least one slot"),
    ],
)
def test_invalid_layouts_name_the_problem(names, ranges, message):
    with pytest.raises(ValueError, match=message):
        ActionTokenLayout(names, ranges)


def test_allowed_mask_target_bounds_and_id_check():
    layout = ActionTokenLayout.from_slot_sizes((3, 2, 2), 10)
    allowed = layout.allowed_mask(20)
    assert allowed.shape == (3, 20)
    assert allowed.nonzero()[:, 1].tolist() == [10, 11, 12, 13, 14, 15, 16]
    lo, hi = layout.target_bounds(torch.tensor([9, 10, 12, 13, 16, 17]))
    assert lo.tolist() == [-1, 10, 10, 13, 15, -1] and hi.tolist() == [-1, 13, 13, 15, 17, -1]
    layout.check_ids(np.array([[10, 13, 15, 12, 14, 16]]))
    with pytest.raises(ValueError, match=r"2 action token ids outside their slot: \(batch 0, step 0, rotation: "
                       r"id 12 not in \[13, 15\)\), \(batch 0, step 1, gripper: id 9 not in \[15, 17\)\)"):  # fmt: skip
        layout.check_ids(np.array([[10, 12, 15, 12, 14, 9]]))
    with pytest.raises(ValueError, match="exceeds the vocabulary of 16 ids"):
        layout.allowed_mask(16)


def test_check_token_layout_lists_every_problem_and_names_both_sides():
    layout = ActionTokenLayout.from_slot_sizes((3, 2, 2), 10)  # ids [10, 17)
    check_token_layout(layout, "mine", expected=ActionTokenLayout.from_slot_sizes((3, 2, 2), 10),
                       vocab_size=17, action_tokens=(10, 7), num_action_tokens=7)  # fmt: skip
    other = ActionTokenLayout.from_slot_sizes((2, 3, 2), 10)
    with pytest.raises(ValueError) as err:
        check_token_layout(layout, "the processor", expected=other, expected_name="the config", vocab_size=16,
                           vocab_name="the model's vocabulary", action_tokens=(11, 7), num_action_tokens=8,
                           hint="load both from one folder")  # fmt: skip
    message = str(err.value)
    assert message.startswith(
        "action-token layouts disagree: the processor has translation [10, 13) | rotation [13, 15) | gripper "
        "[15, 17), the config has translation [10, 12) | rotation [12, 15) | gripper [15, 17); "
    )
    assert "exceeds the model's vocabulary of 16 ids" in message
    assert "must lie in the action tokens [11, 18)" in message
    assert "the processor has 8 action tokens, the config has spatial_token_num=7" in message
    assert message.endswith("; load both from one folder")
    with pytest.raises(ValueError, match="action-token layouts disagree: a has .*, b has"):
        layout.check_matches(other, "a", "b")
    layout.check_matches(None, "a", "b")  # nothing to compare


@pytest.mark.parametrize("tokenizer", [SpatialActionTokenizer.uniform(TINY_BINS), LinearActionTokenizer(16)])
def test_both_tokenizers_implement_the_protocol(tokenizer):
    assert isinstance(tokenizer, ActionTokenizer)
    k = tokenizer.tokens_per_step
    assert len(tokenizer.slot_names) == len(tokenizer.slot_ranges) == k
    assert max(hi for _, hi in tokenizer.slot_ranges) == tokenizer.vocab_size
    actions = np.random.default_rng(0).uniform(-1, 1, (2, 5, 7))
    offsets = tokenizer.encode(actions)
    assert offsets.shape == (2, 5, k) and offsets.dtype == np.int64
    assert tokenizer.decode(offsets).shape == (2, 5, 7)
    assert torch.equal(tokenizer.encode(torch.from_numpy(actions)), torch.from_numpy(offsets))
    layout = tokenizer.token_layout(100)
    assert layout.tokens_per_step == k and layout.offset_ranges(100) == tuple(tokenizer.slot_ranges)
    assert build_action_tokenizer(tokenizer.bin_policy, tokenizer.action_config) == tokenizer
    assert type(tokenizer).from_dict(json.loads(json.dumps(tokenizer.to_dict()))) == tokenizer


def test_the_protocol_refuses_an_incomplete_tokenizer():
    class NoDecode:
        tokens_per_step, slot_names, vocab_size, slot_ranges = 1, ("a",), 4, ((0, 4),)
        bin_policy, action_config = {}, {}

        def encode(self, actions_norm):
            return actions_norm

        def token_layout(self, action_token_begin_idx):
            return ActionTokenLayout(("a",), ((action_token_begin_idx, action_token_begin_idx + 4),))

        def to_dict(self):
            return {}

    assert not isinstance(NoDecode(), ActionTokenizer)


def test_build_action_tokenizer_from_saved_state():
    grids = SpatialActionTokenizer.uniform(TINY_BINS)
    assert build_action_tokenizer(grids.bin_policy, grids.action_config) == grids
    linear = LinearActionTokenizer(256)
    assert build_action_tokenizer(linear.bin_policy, linear.action_config) == linear
    with pytest.raises(ValueError, match="num_bins"):
        build_action_tokenizer(grids.bin_policy, {})


# ---------------------------------------------------------------------------------------------- config
def test_config_stores_one_layout_and_reads_legacy_slot_sizes():
    cfg = SpatialVLAConfig.tiny(use_vision_zoe=False)
    saved = cfg.to_dict()
    assert "action_slot_sizes" not in saved
    assert saved["action_token_layout"]["slot_ranges"] == [[1239, 1303], [1303, 1367], [1367, 1369]]
    assert cfg.action_slot_sizes == [64, 64, 2]  # legacy view
    legacy = dict(saved)
    del legacy["action_token_layout"]
    legacy["action_slot_sizes"] = [64, 64, 2]  # a config.json written before the layout existed
    assert SpatialVLAConfig.from_dict(legacy).get_action_token_layout() == cfg.get_action_token_layout()
    linear = SpatialVLAConfig.tiny(use_vision_zoe=False, action_tokenizer=LinearActionTokenizer(256))
    assert linear.spatial_token_num == 256 and linear.action_slot_sizes is None
    assert linear.get_action_token_layout().tokens_per_step == 7


def test_config_rejects_layouts_outside_the_action_tokens_and_disagreeing_fields():
    outside = {"slot_names": ["a"], "slot_ranges": [[1200, 1300]]}
    with pytest.raises(ValueError, match=r"must lie in the action tokens \[1239, 1369\)"):
        SpatialVLAConfig.tiny(use_vision_zoe=False, action_token_layout=outside)
    both = SpatialVLAConfig.tiny(use_vision_zoe=False).to_dict()
    both["action_token_layout"] = {
        "slot_names": ["a", "b", "c"],
        "slot_ranges": [[1239, 1300], [1300, 1367], [1367, 1369]],
    }
    both["action_slot_sizes"] = [64, 64, 2]
    with pytest.raises(ValueError, match=r"disagree: action_token_layout has a \[1239, 1300\).*"
                       r"action_slot_sizes has translation \[1239, 1303\)"):  # fmt: skip
        SpatialVLAConfig.from_dict(both)


# ---------------------------------------------------------------------------------------------- loading
def _save_tiny(tmp_path, edit=None, with_processor=True):
    """A tiny model (+ its processor) saved in ``tmp_path``; ``edit(config_dict)`` rewrites config.json."""
    model = make_tiny_model(seed=0)
    model.save_pretrained(tmp_path)
    if with_processor:
        _grid_processor().save_pretrained(tmp_path)
    if edit is not None:
        path = tmp_path / "config.json"
        cfg = json.loads(path.read_text())
        edit(cfg)
        path.write_text(json.dumps(cfg))
    return model


def _drop_layout(cfg):
    cfg.pop("action_token_layout", None)
    cfg.pop("action_slot_sizes", None)


def test_checkpoint_with_legacy_slot_sizes_loads(tmp_path):
    def to_legacy(cfg):
        _drop_layout(cfg)
        cfg["action_slot_sizes"] = [64, 64, 2]

    model = _save_tiny(tmp_path, to_legacy, with_processor=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback guess needed
        again = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path).eval()
        assert again.action_token_layout == model.action_token_layout
    batch = make_prompt_batch(model.config, [4, 7], seed=2)
    assert torch.equal(
        again.predict_action(**batch).action_token_ids, model.predict_action(**batch).action_token_ids
    )


def test_released_config_takes_the_layout_from_the_folder_processor(tmp_path):
    _save_tiny(tmp_path, _drop_layout)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path)
    assert model.action_token_layout == _grid_processor().action_token_layout


@requires_fixture
def test_released_fixture_layout_comes_from_its_bin_policy():
    from spatialvla.processing_spatialvla import SpatialVLAProcessor

    assert "action_token_layout" not in json.loads((FIXTURE_CHECKPOINT / "config.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = SpatialVLAForConditionalGeneration.from_pretrained(FIXTURE_CHECKPOINT)
        layout = model.action_token_layout
    assert layout == SpatialVLAProcessor.from_pretrained(FIXTURE_CHECKPOINT).action_token_layout
    assert layout.slot_ranges == ((1239, 1303), (1303, 1367), (1367, 1369))


def test_released_config_alone_uses_the_released_split_with_one_warning(tmp_path):
    _save_tiny(tmp_path, _drop_layout, with_processor=False)
    model = SpatialVLAForConditionalGeneration.from_pretrained(tmp_path).eval()
    batch = make_prompt_batch(model.config, [3], seed=4)
    with pytest.warns(UserWarning, match="no action_token_layout") as record:
        model.predict_action(**batch)
        model.predict_action(**batch)
    assert sum("action_token_layout" in str(w.message) for w in record) == 1
    assert model.action_token_layout.slot_sizes == (64, 64, 2)


def test_folder_processor_that_disagrees_with_the_config_raises_naming_both(tmp_path):
    def other_split(cfg):
        cfg["action_token_layout"] = ActionTokenLayout.from_slot_sizes((66, 62, 2), 1239).to_dict()

    _save_tiny(tmp_path, other_split)
    with pytest.raises(ValueError, match=r"processor_config.json \(bin_policy\) has translation \[1239, 1303\).*"
                       r"config.json \(action_token_layout\) has translation \[1239, 1305\)"):  # fmt: skip
        SpatialVLAForConditionalGeneration.from_pretrained(tmp_path)


def test_adopting_the_processor_layout_checks_and_fills_the_config():
    from spatialvla.checkpoint_spatialvla import adopt_processor_layout

    processor = _grid_processor()
    model = make_tiny_model(seed=0)
    model.config.set_action_token_layout(None)
    adopt_processor_layout(model.config, processor)
    assert model.config.get_action_token_layout() == processor.action_token_layout
    batch = make_prompt_batch(model.config, [5, 2], seed=3)
    out = model.predict_action(
        **batch, processor=processor, unnorm_key=["robot_a", "robot_b"]
    )  # per-sample keys
    assert out.actions.shape == (2, 4, 7)
    for i, key in enumerate(("robot_a", "robot_b")):
        ref = processor.decode_actions(out.action_token_ids[i], unnorm_key=key)
        assert torch.equal(out.actions[i], ref["actions"][0])
        assert torch.equal(out.actions_norm[i], ref["actions_norm"][0])
    with pytest.raises(ValueError, match="several statistics are available"):
        model.predict_action(**batch, processor=processor)
    wrong = make_tiny_model(seed=0, action_slot_sizes=(66, 62, 2))
    with pytest.raises(ValueError, match=r"the processor \(bin_policy\) has .* the model \(config.action_token_"
                       r"layout\) has translation \[1239, 1305\)"):  # fmt: skip
        adopt_processor_layout(wrong.config, processor)
    with pytest.raises(ValueError, match="disagree"):
        wrong.predict_action(**batch, processor=processor, unnorm_key="robot_a")


# ---------------------------------------------------------------------------------------------- trainer
@pytest.mark.parametrize("tokenizer", [SpatialActionTokenizer.uniform(TINY_BINS), LinearActionTokenizer(256)])
def test_trainer_metrics_pick_within_each_slot(tokenizer):
    """Logits favour an id outside the target's slot: the metric still predicts within the slot."""
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.trainer import action_token_metrics

    processor = build_tiny_processor(tokenizer, STATS)
    layout = processor.action_token_layout
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(2, 4, 7))
    actions[..., 6] = rng.integers(0, 2, size=(2, 4))
    ids = torch.from_numpy(processor.encode_actions(actions))  # (2, 4k)
    eos = torch.full((2, 1), processor.tokenizer.eos_token_id)
    labels = torch.cat([torch.full((2, 1), -100), ids, eos], dim=1)
    targets = labels[:, 1:][labels[:, 1:] != -100]
    vocab = layout.id_span[1] + 5
    logits = torch.zeros(targets.numel(), vocab)
    logits[torch.arange(targets.numel()), targets] = 1.0  # the right answer ...
    logits[:, -1] = 5.0  # ... but a non-action id scores higher
    sums = action_token_metrics(logits, labels, processor)
    n_action = 2 * 4 * layout.tokens_per_step
    assert sums.tolist() == [n_action, n_action, 0.0, 2 * 4 * 7]


# ---------------------------------------------------------------------------------------------- linear e2e
def test_linear_tokenizer_trains_saves_loads_and_decodes_constrained(tmp_path):
    """The 7-token linear baseline through the pre-training functions (what ``pretrain --grid linear``
    runs), saved, loaded with the Auto classes (remote code) and decoded under its 7-slot constraint."""
    from transformers import AutoModel, AutoProcessor, TrainingArguments

    from spatialvla.lerobot_io import write_synthetic_dataset
    from spatialvla.train.arguments import DataArguments
    from spatialvla.train.builders import (
        build_action_grids,
        build_frame_datasets,
        pooled_actions_norm,
        tiny_model_and_processor,
    )
    from spatialvla.train.trainer import make_trainer, train_and_save

    root = write_synthetic_dataset(tmp_path / "syn", lengths=(6, 6), height=32, width=32, seed=0)
    data_args = DataArguments(
        dataset=[f"syn={root}"], depth_key="observation.depth", intrinsic_feature="observation.intrinsic",
        augment=False,
    )  # fmt: skip
    frames = build_frame_datasets(data_args, horizon=4, seed=0)
    grids = build_action_grids("linear", pooled_actions_norm(frames), None, 0.5)
    torch.manual_seed(0)
    model, processor = tiny_model_and_processor(frames, grids)
    assert model.action_token_layout == processor.action_token_layout
    out_dir = tmp_path / "run"
    args = TrainingArguments(
        output_dir=str(out_dir), max_steps=4, per_device_train_batch_size=4, learning_rate=4e-3, use_cpu=True,
        report_to="none", save_strategy="no", logging_steps=2, disable_tqdm=True, dataloader_num_workers=0,
    )  # fmt: skip
    trainer = make_trainer(model, processor, frames["syn"], args)
    train_and_save(trainer, processor, args)
    logs = [r for r in trainer.state.log_history if "action_accuracy" in r]
    assert logs and 0.0 <= logs[-1]["action_accuracy"] <= 1.0 and np.isfinite(logs[-1]["action_l1"])
    saved = json.loads((out_dir / "config.json").read_text())
    assert saved["action_token_layout"]["slot_names"] == ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]

    shutil.rmtree(tmp_path / "syn")  # the checkpoint must not need the data
    loaded = AutoModel.from_pretrained(out_dir, trust_remote_code=True).eval()
    proc = AutoProcessor.from_pretrained(out_dir, trust_remote_code=True)
    assert type(loaded).__module__.startswith("transformers_modules")
    image = (np.random.default_rng(1).random((32, 32, 3)) * 255).astype(np.uint8)
    K = np.array([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]], np.float32)
    inputs = proc(images=[image, image[::-1]], text=["do it", "do it"], depth=[np.full((32, 32), 1.2)] * 2,
                  intrinsic=np.stack([K, K]))  # fmt: skip
    out = loaded.predict_action(**inputs, processor=proc, unnorm_key="syn")
    lo, hi = proc.action_token_layout.slot_ranges[0]
    assert out.action_token_ids.shape == (2, 28)
    assert bool(((out.action_token_ids >= lo) & (out.action_token_ids < hi)).all())
    assert out.actions.shape == (2, 4, 7) and torch.isfinite(out.actions).all()
    assert set(out.actions[..., 6].unique().tolist()) <= {0.0, 1.0}
    # generate() + the package's logits processor on the remote-code model's layout: the same tokens
    from spatialvla import ActionSlotLogitsProcessor

    prompt_len = inputs["input_ids"].shape[1]
    constraint = ActionSlotLogitsProcessor(loaded.action_token_layout, prompt_len)
    generated = loaded.generate(**inputs, max_new_tokens=28, do_sample=False, logits_processor=[constraint])
    assert torch.equal(generated[:, prompt_len:], out.action_token_ids)
