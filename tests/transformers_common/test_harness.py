"""The pieces of scripts/transformers_common_tests.py that need no download: the JUnit summary, the import scan
that decides which stand-ins an sdist needs, and the refusal of an sdist without the common test files."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import pytest

JUNIT = """<?xml version="1.0" encoding="utf-8"?>
<testsuites><testsuite name="pytest" tests="4">
<testcase classname="test_common_spatialvla.SpatialVLAModelTest" name="test_save_load" time="0.1"/>
<testcase classname="test_common_spatialvla.SpatialVLAModelTest" name="test_model_base_model_prefix">
<failure message="AssertionError: False is not true">traceback line 1
traceback line 2</failure></testcase>
<testcase classname="test_common_spatialvla.SpatialVLAProcessorTest" name="test_kwargs">
<error message="">
ValueError: images_kwargs not supported
more</error></testcase>
<testcase classname="test_common_spatialvla.SpatialVLAModelTest" name="test_flash">
<skipped type="pytest.skip" message="test requires Flash Attention">skip</skipped></testcase>
</testsuite></testsuites>
"""


@pytest.fixture(scope="module")
def harness(script_module):
    return script_module("transformers_common_tests")


def test_parse_junit_sorts_outcomes_with_names_and_first_message_lines(harness, tmp_path):
    path = tmp_path / "junit.xml"
    path.write_text(JUNIT)
    out = harness.parse_junit(path)
    assert out["passed"] == ["SpatialVLAModelTest::test_save_load"]
    assert out["failed"] == [
        {
            "name": "SpatialVLAModelTest::test_model_base_model_prefix",
            "message": "AssertionError: False is not true",
        },
        {
            "name": "SpatialVLAProcessorTest::test_kwargs",
            "message": "ValueError: images_kwargs not supported",
        },
    ]
    assert out["skipped"] == [
        {"name": "SpatialVLAModelTest::test_flash", "reason": "test requires Flash Attention"}
    ]


def _source_tree(root: Path, modeling_imports: str) -> Path:
    """A minimal extracted sdist: the three common test files, the modeling one with ``modeling_imports``."""
    (root / "tests").mkdir(parents=True)
    (root / "tests" / "test_modeling_common.py").write_text(modeling_imports)
    (root / "tests" / "test_configuration_common.py").write_text(
        "from .utils.test_configuration_utils import config_common_kwargs\n"
    )
    (root / "tests" / "test_processing_common.py").write_text(
        "from fetch_hub_objects_for_ci import url_to_local_path\n"
    )
    return root


def test_relative_imports_resolve_packages_and_the_ci_helper(harness, tmp_path):
    src = _source_tree(
        tmp_path / "src", "from .generation.test_utils import GenerationTesterMixin\nimport os\n"
    )
    assert harness.relative_imports(src / "tests" / "test_modeling_common.py", src) == {
        "tests/generation/test_utils.py"
    }
    assert harness.relative_imports(src / "tests" / "test_processing_common.py", src) == {
        "utils/fetch_hub_objects_for_ci.py"
    }


def test_stand_ins_fill_only_missing_files_and_unknown_imports_raise(harness, tmp_path):
    src = _source_tree(tmp_path / "ok", "from .generation.test_utils import GenerationTesterMixin\n")
    (src / "tests" / "__init__.py").write_text("# shipped\n")
    written = harness.add_stand_ins(src)
    assert "tests/__init__.py" not in written and (src / "tests" / "__init__.py").read_text() == "# shipped\n"
    assert {"tests/generation/test_utils.py", "utils/fetch_hub_objects_for_ci.py"} <= set(written)
    assert "class GenerationTesterMixin" in (src / "tests" / "generation" / "test_utils.py").read_text()

    bad = _source_tree(tmp_path / "bad", "from .models.llama.helpers import something\n")
    with pytest.raises(SystemExit, match="tests/models/llama/helpers.py"):
        harness.add_stand_ins(bad)


def test_an_sdist_without_the_common_test_files_is_refused_naming_them(harness, tmp_path):
    sdist = tmp_path / "transformers-0.0.0.tar.gz"
    with tarfile.open(sdist, "w:gz") as tar:
        for name in ("transformers-0.0.0/setup.py", "transformers-0.0.0/tests/test_modeling_common.py"):
            data = b"# file\n"
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    with pytest.raises(SystemExit, match="test_configuration_common.py"):
        harness.extract_tests(sdist, tmp_path / "out")
