"""Hub packaging: the model card's metadata and usage snippet, and the README demo."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from huggingface_hub import ModelCard

from spatialvla.examples import random_model_demo as demo


@pytest.fixture(scope="module")
def hub_folder(tmp_path_factory):
    return demo.build_and_save(tmp_path_factory.mktemp("hub") / "tiny")


def test_card_metadata(hub_folder):
    card = ModelCard.load(hub_folder / "README.md")
    meta = card.data.to_dict()
    assert meta["library_name"] == "transformers"
    assert meta["pipeline_tag"] == "robotics"
    assert {"robotics", "vision-language-action", "spatialvla"} <= set(meta["tags"])
    assert "130 (translation 64 / rotation 64 / gripper 2)" in card.text
    assert "`demo_robot`" in card.text


def test_saved_folder_is_self_contained(hub_folder):
    from spatialvla.hub import HUB_FILES

    names = {p.name for p in hub_folder.iterdir()}
    assert {"configuration_spatialvla.py", "modeling_spatialvla.py", "processing_spatialvla.py"} <= names
    assert {"ego3d.py", "action_tokenizer.py", "depth_zoe.py", "validation.py"} <= names  # relative imports
    assert set(HUB_FILES) <= names
    assert {p.name for p in hub_folder.glob("*.py")} == set(HUB_FILES)  # nothing else travels
    config = json.loads((hub_folder / "config.json").read_text())
    processor_config = json.loads((hub_folder / "processor_config.json").read_text())
    assert config["auto_map"] == {
        "AutoConfig": "configuration_spatialvla.SpatialVLAConfig",
        "AutoModel": "modeling_spatialvla.SpatialVLAForConditionalGeneration",
    }
    assert processor_config["auto_map"]["AutoProcessor"] == "processing_spatialvla.SpatialVLAProcessor"


def test_card_usage_snippet_runs_as_written(hub_folder):
    text = (hub_folder / "README.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    # the snippet names a user's image file: point it at the shipped example, nothing else changes
    snippet = snippet.replace('"scene.png"', repr(str(demo.EXAMPLE_IMAGE)))
    namespace: dict = {}
    exec(compile(snippet, "model_card_snippet", "exec"), namespace)
    actions = np.asarray(namespace["actions"])
    assert actions.shape == (1, 4, 7)
    assert np.isfinite(actions).all()
    assert set(np.unique(actions[..., 6])) <= {0.0, 1.0}


def test_demo_main_prints_a_chunk(tmp_path, capsys):
    assert demo.main(["--out", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    report = json.loads(out[out.index("{") :])
    actions = np.asarray(report["actions"])
    assert actions.shape == (4, 7) and np.isfinite(actions).all()
    assert report["model_class"].endswith("modeling_spatialvla.SpatialVLAForConditionalGeneration")
    assert report["model_class"].startswith("transformers_modules")  # loaded as remote code, not our package
    ids = np.asarray(report["action_token_ids"])
    assert ids.shape == (1, 12)


def _tiny_pair(slot_sizes):
    from spatialvla import SpatialActionTokenizer, SpatialVLAConfig, SpatialVLAForConditionalGeneration
    from spatialvla.tiny_tokenizer import build_tiny_processor

    grids = SpatialActionTokenizer.from_gaussians(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
    processor = build_tiny_processor(grids, demo.DEMO_STATISTICS, words=demo.DEMO_WORDS)
    config = SpatialVLAConfig.tiny(
        use_vision_zoe=False,
        base_vocab_size=len(processor.tokenizer) - grids.vocab_size,
        action_slot_sizes=slot_sizes,
    )
    return SpatialVLAForConditionalGeneration(config), processor


def test_save_writes_the_processor_layout_into_the_config(tmp_path):
    from spatialvla.hub import save_hub_folder

    model, processor = _tiny_pair((64, 64, 2))
    model.config.set_action_token_layout(None)  # as in a released config.json
    save_hub_folder(model, processor, tmp_path / "m")
    saved = json.loads((tmp_path / "m" / "config.json").read_text())
    assert saved["action_token_layout"] == processor.action_token_layout.to_dict()
    b = processor.action_token_begin_idx
    assert saved["action_token_layout"]["slot_ranges"] == [[b, b + 64], [b + 64, b + 128], [b + 128, b + 130]]
    assert "action_slot_sizes" not in saved  # one source of truth in the file


def test_save_rejects_a_layout_that_disagrees_with_the_grids(tmp_path):
    from spatialvla.hub import save_hub_folder

    model, processor = _tiny_pair((66, 62, 2))
    b = processor.action_token_begin_idx
    with pytest.raises(
        ValueError,
        match=rf"disagree: the processor \(bin_policy\) has translation \[{b}, {b + 64}\).*"
        rf"the model \(config.action_token_layout\) has translation \[{b}, {b + 66}\)",
    ):
        save_hub_folder(model, processor, tmp_path / "m")


def test_card_describes_the_linear_layout():
    from spatialvla import LinearActionTokenizer
    from spatialvla.hub import render_model_card

    layout = LinearActionTokenizer(256).token_layout(1239)
    card = render_model_card(
        title="t", repo_id="r", layout=layout, chunk=4, attention_mode="causal", use_vision_zoe=False,
        unnorm_keys=["a"],
    )  # fmt: skip
    assert "7 tokens per action step" in card
    assert "256 shared by the 7 slots x / y / z / roll / pitch / yaw / gripper" in card
    assert "(1, 28)" in card


def test_card_names_the_ego3d_sampling():
    from spatialvla import LinearActionTokenizer
    from spatialvla.hub import render_model_card

    common = dict(title="t", repo_id="r", layout=LinearActionTokenizer(256).token_layout(1239), chunk=4,
                  attention_mode="causal", use_vision_zoe=False, unnorm_keys=["a"], ego3d_sampling=(8, 16))  # fmt: skip
    assert "| depth | sensor depth only (no depth model); Ego3D back-projects 8 x 8 block-mean depths per 16 px " \
        "patch (2 px blocks) |" in render_model_card(**common)  # fmt: skip
    assert "block-mean" not in render_model_card(**common, use_ego3d=False)
