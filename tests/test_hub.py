"""Hub packaging: the model card's metadata, usage snippet and results (a saved tiny folder and the shipped
MetaWorld policy's card), and the README demo."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
from huggingface_hub import ModelCard

from spatialvla.examples import random_model_demo as demo

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "examples" / "metaworld_policy"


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


def run_card_snippet(card: Path) -> np.ndarray:
    """Execute the first python block of a card exactly as written; returns its ``actions``."""
    snippet = re.search(r"```python\n(.*?)```", card.read_text(), re.S).group(1)
    namespace: dict = {}
    exec(compile(snippet, f"{card} snippet", "exec"), namespace)
    return np.asarray(namespace["actions"])


def test_card_usage_snippet_runs_as_written(hub_folder):
    actions = run_card_snippet(hub_folder / "README.md")
    assert actions.shape == (1, 4, 7)
    assert np.isfinite(actions).all()
    assert set(np.unique(actions[..., 6])) <= {0.0, 1.0}


def test_shipped_card_is_a_hub_card():
    card = ModelCard.load(SHIPPED / "README.md")
    meta = card.data.to_dict()
    assert meta["library_name"] == "transformers" and meta["pipeline_tag"] == "robotics"
    assert meta["license"] == "mit"
    assert {"robotics", "vision-language-action", "spatialvla", "metaworld"} <= set(meta["tags"])
    headings = re.findall(r"^## (.+)$", card.text, re.M)
    assert headings[:4] == ["Usage", "Results", "Training data and budget", "Limitations"], headings
    assert "2501.15830" in card.text  # the paper
    local = [t for t in re.findall(r"\]\(([^)]+)\)", card.text) if not t.startswith("http")]
    assert local and all((SHIPPED / t).is_file() for t in local), local  # the learning curve travels with it


def test_shipped_card_snippet_runs_as_written(monkeypatch):
    monkeypatch.chdir(ROOT)  # the snippet names the folder as the repository holds it
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    weights = hashlib.sha256((SHIPPED / "model.safetensors").read_bytes()).hexdigest()
    actions = run_card_snippet(SHIPPED / "README.md")
    assert actions.shape == (1, 4, 7) and actions.dtype == np.float32
    assert np.isfinite(actions).all()
    assert set(np.unique(actions[..., 6])) <= {0.0, 1.0}
    assert hashlib.sha256((SHIPPED / "model.safetensors").read_bytes()).hexdigest() == weights


def test_shipped_card_results_equal_results_json():
    results = json.loads((SHIPPED / "results.json").read_text())
    text = (SHIPPED / "README.md").read_text()
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")[1:]]
            for ln in text.splitlines() if ln.startswith("| ") and ln.split("|")[1].strip() in results["main"]["tasks"]}  # fmt: skip
    assert list(rows) == list(results["main"]["tasks"])
    for task, r in results["main"]["tasks"].items():
        success, interval = rows[task][:2]
        assert success == f"{r['successes']}/{r['episodes']} = {r['success_rate']:.2f}"
        assert interval == "[{:.2f}, {:.2f}]".format(*r["ci95"])
        blank = results["blank"]["tasks"].get(task)
        assert (f"{blank['successes']}/{blank['episodes']}" if blank else "-") in rows[task][2:]


def test_results_table_columns():
    from spatialvla.hub import results_table

    results = {
        "main": {"tasks": {"a": {"successes": 3, "episodes": 4, "ci95": [0.30, 0.954], "mean_steps_to_success": 12.4},
                           "b": {"successes": 0, "episodes": 4, "ci95": [0.0, 0.49], "mean_steps_to_success": None}}},
        "blank": {"tasks": {"a": {"successes": 1, "episodes": 2, "ci95": [0.1, 0.9]}}},
    }  # fmt: skip
    assert results_table(results).splitlines() == [
        "| task | success (4 episodes) | Wilson 95% | mean steps to success | constant image (2 ep.) |",
        "|---|---|---|---|---|",
        "| a | 3/4 = 0.75 | [0.30, 0.95] | 12 | 1/2 |",
        "| b | 0/4 = 0.00 | [0.00, 0.49] | - | - |",
    ]


def test_metaworld_card_fields(tmp_path):
    from spatialvla.hub import METAWORLD_LIMITATIONS, metaworld_card

    results = {"main": {"tasks": {"reach": {"successes": 9, "episodes": 10, "ci95": [0.6, 0.98]},
                                  "push": {"successes": 1, "episodes": 10, "ci95": [0.02, 0.4]}}}}  # fmt: skip
    card = metaworld_card(
        results=results, command="python -m x --workdir w", demos={"reach": 3, "push": 2},
        collection={"seed": 0, "camera": "corner4", "crop": [0.1, 0.2, 0.5, 0.5], "image_size": 64,
                    "max_steps": 50, "action_noise_m": 0.002, "eval_seed": 0},
        budget={"collect_s": 600.0, "frames": 1234, "train_s": 1200.0, "trained_on": ["cpu X"]},
        training="Training: T.", selection="Checkpoint: C.", limitations=["Own."], instruction="Reach a goal position",
    )  # fmt: skip
    assert card["limitations"] == ["Below 80% held-out success: push 0.10.", "Own.", *METAWORLD_LIMITATIONS]
    assert card["instruction"] == "Reach a goal position" and card["extra_tags"] == ["metaworld"]
    data = card["training_data"]
    assert data.startswith("5 successful scripted-expert demos (reach 3, push 2)")
    assert "2 mm/step" in data and "resized to 64 px" in data
    assert "Budget: collection 600 s (1,234 frames), training 1,200 s = 30 minutes on cpu X." in data
    assert "```bash\npython -m x --workdir w\n```" in data
    assert "seed 0 (never used for collection), 50-step limit" in card["results_setting"]


def test_write_model_card_leaves_the_weights_alone(hub_folder):
    from spatialvla.hub import write_model_card

    weights = (hub_folder / "model.safetensors").read_bytes()
    before = (hub_folder / "README.md").read_text()
    write_model_card(hub_folder, title="Renamed", repo_id=str(hub_folder))
    after = (hub_folder / "README.md").read_text()
    assert "# Renamed" in after and after.replace("# Renamed", "# SpatialVLA tiny random demo") == before
    assert (hub_folder / "model.safetensors").read_bytes() == weights
    write_model_card(hub_folder, title="SpatialVLA tiny random demo", repo_id=str(hub_folder))  # restore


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
    from spatialvla import SpatialVLAConfig, SpatialVLAForConditionalGeneration
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    grids = gaussian_grids(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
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
