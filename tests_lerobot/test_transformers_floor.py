"""What this environment adds to the main suite: transformers at our floor (LeRobot 0.6.1 resolves 5.24.x).

A processor folder that also holds the model's ``config.json`` (model type ``spatialvla``, remote code) loads
without asking "Do you wish to run the custom code?": transformers 5.24-5.26 ignore ``tokenizer=`` in
``ProcessorMixin.from_pretrained`` and would load the tokenizer again through ``AutoTokenizer``.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import sys, tempfile
    sys.path.insert(0, {tests!r})
    from conftest import make_tiny_config
    from spatialvla.action_tokenizer import SpatialActionTokenizer
    from spatialvla.processing_spatialvla import SpatialVLAProcessor
    from spatialvla.tiny_tokenizer import build_tiny_processor

    bins = {{"translation": {{"theta_bins": 2, "phi_bins": 4, "r_bins": 2}},
             "rotation": {{"roll_bins": 2, "pitch_bins": 2, "yaw_bins": 2}}, "gripper": 2}}
    stats = {{"a/1": {{"action": {{"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}}}}}}
    saved = build_tiny_processor(SpatialActionTokenizer.uniform(bins), stats)
    folder = tempfile.mkdtemp()
    saved.save_pretrained(folder)
    make_tiny_config().save_pretrained(folder)
    loaded = SpatialVLAProcessor.from_pretrained(folder)
    text = "pick up the red block"
    assert loaded.tokenizer(text).input_ids == saved.tokenizer(text).input_ids
    print("loaded", type(loaded.tokenizer).__name__)
    """
)


def test_processor_folder_with_a_model_config_loads_without_a_prompt(tmp_path):
    import transformers

    from spatialvla import __file__ as package_file

    tests = str(__import__("pathlib").Path(package_file).parent / "tests")
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(tests=tests)],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=300,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]
    assert "Do you wish to run the custom code" not in out, (transformers.__version__, out[-2000:])
    assert "loaded" in run.stdout
