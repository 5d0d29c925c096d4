"""Run transformers' own common tests against SpatialVLA (tiny configs, CPU, no Hub downloads).

The common test machinery (``ModelTesterMixin``, ``ConfigTester``, ``ProcessorTesterMixin``) is not part of
the transformers wheel; it is in the source distribution of the same version. This script

1. finds the installed transformers version;
2. downloads that version's sdist with ``pip download --no-deps --no-binary :all: transformers==<version>``
   (or takes ``--sdist PATH``);
3. extracts its ``tests/`` (and ``utils/``, if present) into ``--workdir``; the modules the three common test
   files import but the sdist does not ship (``tests/__init__.py``, ``tests/utils/test_configuration_utils.py``,
   ``tests/generation/test_utils.py``, ``tests/exporters/test_export.py``, ``utils/fetch_hub_objects_for_ci.py``)
   are written as the small stand-ins in :data:`STAND_INS`, each with the reason and what it disables;
4. runs pytest on ``tests/transformers_common/test_common_spatialvla.py`` with ``SPATIALVLA_TRANSFORMERS_TESTS``
   pointing at the extracted source (without it, that module is skipped, as in the normal test suite);
5. prints a summary (passed / failed / skipped, with names, failure messages and skip reasons) and writes it
   as JSON (``--json``, default ``<workdir>/summary.json``).

Usage::

    python scripts/transformers_common_tests.py [--workdir DIR] [--sdist PATH] [--json PATH] [-k EXPR]

Exit status: 0 when every selected test passed or was skipped, 1 when some failed, 2 when the harness could
not be set up (no sdist, the common test files missing from it, a test requirement not installed).
"""

from __future__ import annotations

import argparse
import ast
import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TEST_MODULE = REPO / "tests" / "transformers_common" / "test_common_spatialvla.py"
#: the environment variable the test module reads: the folder holding the extracted ``tests/`` package
ENV_VAR = "SPATIALVLA_TRANSFORMERS_TESTS"
#: the common test files this harness runs, relative to the sdist root
COMMON_FILES = (
    "tests/test_modeling_common.py",
    "tests/test_configuration_common.py",
    "tests/test_processing_common.py",
)
#: third-party packages the common test files import that the project's own test extra may lack
TEST_REQUIREMENTS = {"parameterized": "parameterized"}

_CONFIG_COMMON_KWARGS = '''"""Stand-in: the PreTrainedConfig keywords ConfigTester.check_config_arguments_init sets and reads back."""

config_common_kwargs = {
    "return_dict": False,
    "output_hidden_states": True,
    "output_attentions": True,
    "dtype": "float16",
    "chunk_size_feed_forward": 5,
    "architectures": ["BertModel"],
    "id2label": {0: "label"},
    "label2id": {"label": "0"},
    "problem_type": "regression",
}
'''

_GENERATION_TEST_UTILS = '''"""Stand-in: the sdist ships no generation tests, so no generate() test can be run from it.

Only the name is needed (test_modeling_common imports it for an issubclass check); the SpatialVLA test
classes do not inherit it.
"""


class GenerationTesterMixin:
    pass
'''

_EXPORT_TEST = '''"""Stand-in: the sdist ships no exporter tests; ModelTesterMixin inherits this empty base, so the
torch.export tests of tests/exporters are not run."""


class ExportTesterMixin:
    pass
'''

_FETCH_HUB_OBJECTS = '''"""Stand-in for transformers' CI helper: a local file for a Hub URL, with no network.

Image URLs map to a deterministic synthetic PNG written beside this file (the processor tests only need a
decodable RGB image); any other URL is returned unchanged, as the original does for an object it has not
downloaded.
"""

import hashlib
from pathlib import Path

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def url_to_local_path(url, return_url_if_not_found=True):
    if not str(url).lower().endswith(_IMAGE_SUFFIXES):
        return url
    import numpy as np
    from PIL import Image

    path = Path(__file__).resolve().parent / "hub_objects" / Path(str(url)).name
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        seed = int(hashlib.sha256(str(url).encode()).hexdigest()[:8], 16)
        pixels = np.random.default_rng(seed).integers(0, 256, (480, 640, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(path)
    return str(path)
'''

#: files the common test files import that a transformers sdist may lack -> (why, what it disables, source)
STAND_INS: dict[str, tuple[str, str]] = {
    "tests/__init__.py": ("empty, as upstream (test_configuration_common executes it)", ""),
    "tests/utils/__init__.py": ("package marker", ""),
    "tests/utils/test_configuration_utils.py": (
        "config_common_kwargs for ConfigTester.check_config_arguments_init (which returns early for a composite "
        "config such as SpatialVLAConfig)",
        _CONFIG_COMMON_KWARGS,
    ),
    "tests/generation/__init__.py": ("package marker", ""),
    "tests/generation/test_utils.py": (
        "GenerationTesterMixin name only: the generate() tests are not shipped, so they are not run",
        _GENERATION_TEST_UTILS,
    ),
    "tests/exporters/__init__.py": ("package marker", ""),
    "tests/exporters/test_export.py": (
        "empty ExportTesterMixin base of ModelTesterMixin: the torch.export tests are not run",
        _EXPORT_TEST,
    ),
    "utils/fetch_hub_objects_for_ci.py": (
        "url_to_local_path without network: image URLs -> a synthetic local PNG, others unchanged",
        _FETCH_HUB_OBJECTS,
    ),
}


def transformers_version() -> str:
    """The installed transformers version (its distribution metadata)."""
    return importlib.metadata.version("transformers")


def download_sdist(version: str, workdir: Path) -> Path:
    """``transformers-<version>.tar.gz`` in ``workdir`` (downloaded with pip unless already there)."""
    target = workdir / f"transformers-{version}.tar.gz"
    if target.is_file():
        return target
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:",
           f"transformers=={version}", "-d", str(workdir)]  # fmt: skip
    print("$", " ".join(cmd), flush=True)
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0 or not target.is_file():
        raise SystemExit(
            f"pip download of the transformers {version} sdist failed (exit {done.returncode}); pass --sdist PATH "
            f"to use a local copy.\n{done.stdout[-2000:]}{done.stderr[-2000:]}"
        )
    return target


def extract_tests(sdist: Path, dest: Path) -> tuple[Path, list[str]]:
    """Extract the sdist's ``tests/`` and ``utils/`` under ``dest``; returns (source root, extracted paths).

    Raises ``SystemExit`` naming the sdist's top-level entries when it holds none of :data:`COMMON_FILES`.
    """
    with tarfile.open(sdist) as tar:
        members = tar.getmembers()
        roots = sorted({m.name.split("/", 1)[0] for m in members})
        if len(roots) != 1:
            raise SystemExit(f"{sdist}: expected one top-level folder, found {roots}")
        root = roots[0]
        wanted = [m for m in members if m.name.split("/")[1:2] in (["tests"], ["utils"]) and m.isfile()]
        present = {m.name[len(root) + 1 :] for m in wanted}
        missing = [f for f in COMMON_FILES if f not in present]
        if missing:
            top = sorted(
                {m.name.split("/")[1] for m in members if m.name.count("/") >= 1 and m.name.split("/")[1]}
            )
            raise SystemExit(
                f"{sdist.name} does not ship {missing}: the common tests cannot be taken from this version's "
                f"source distribution (its top level holds {top}; the wheel ships no tests either)"
            )
        dest.mkdir(parents=True, exist_ok=True)
        kwargs = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
        tar.extractall(dest, members=wanted, **kwargs)
    return dest / root, sorted(present)


def relative_imports(path: Path, package_root: Path) -> set[str]:
    """Module files (relative to the source root) that ``path`` imports relatively, plus the ``utils/`` CI
    helpers it imports by name after putting ``utils/`` on ``sys.path``."""
    tree = ast.parse(path.read_text())
    out = set()
    package = path.parent.relative_to(package_root).parts
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)]
            out.add("/".join((*base, *node.module.split("."))) + ".py")
        elif isinstance(node, ast.ImportFrom) and node.module == "fetch_hub_objects_for_ci":
            out.add("utils/fetch_hub_objects_for_ci.py")
    return out


def add_stand_ins(source: Path) -> dict[str, str]:
    """Write the :data:`STAND_INS` missing from ``source``; returns ``{path: reason}`` of those written.

    Raises ``SystemExit`` when a common test file imports a module that is neither shipped nor stood in for.
    """
    needed = set()
    for name in COMMON_FILES:
        needed |= relative_imports(source / name, source)
    unresolved = sorted(p for p in needed if not (source / p).is_file() and p not in STAND_INS)
    if unresolved:
        raise SystemExit(f"the common test files import {unresolved}, which the sdist does not ship")
    written = {}
    for rel, (reason, text) in STAND_INS.items():
        target = source / rel
        if target.is_file():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
        written[rel] = reason
    return written


def check_requirements() -> None:
    """Every package of :data:`TEST_REQUIREMENTS` imports, else ``SystemExit`` with the pip command."""
    missing = [pip for module, pip in TEST_REQUIREMENTS.items() if importlib.util.find_spec(module) is None]
    if missing:
        raise SystemExit(f"transformers' common tests need {missing}: pip install {' '.join(missing)}")


def run_pytest(source: Path, junit: Path, select: str | None, extra: list[str]) -> int:
    """pytest on :data:`TEST_MODULE` with :data:`ENV_VAR` set; the JUnit XML report goes to ``junit``."""
    cmd = [sys.executable, "-m", "pytest", str(TEST_MODULE), "-q", "-p", "no:cacheprovider", "-rN",
           "-W", "ignore::pytest.PytestUnknownMarkWarning", f"--junitxml={junit}"]  # fmt: skip
    if importlib.util.find_spec("xdist") is not None:
        cmd += ["-n", "0"]
    if select:
        cmd += ["-k", select]
    cmd += extra
    env = dict(os.environ, **{ENV_VAR: str(source)})
    print("$", f"{ENV_VAR}={source}", " ".join(cmd), flush=True)
    return subprocess.run(cmd, cwd=REPO, env=env).returncode


def _first_line(text: str | None, limit: int = 300) -> str:
    line = next((ln.strip() for ln in (text or "").splitlines() if ln.strip()), "")
    return line[:limit]


def parse_junit(junit: Path) -> dict[str, list]:
    """``{"passed": [names], "failed": [{name, message}], "skipped": [{name, reason}]}`` of a JUnit XML file;
    names are ``Class::test``."""
    out: dict[str, list] = {"passed": [], "failed": [], "skipped": []}
    for case in ET.parse(junit).getroot().iter("testcase"):
        name = f"{case.get('classname', '').rsplit('.', 1)[-1]}::{case.get('name')}"
        problem = case.find("failure")
        if problem is None:
            problem = case.find("error")
        skipped = case.find("skipped")
        if problem is not None:
            message = problem.get("message") or _first_line(problem.text)
            out["failed"].append({"name": name, "message": _first_line(message)})
        elif skipped is not None:
            out["skipped"].append(
                {"name": name, "reason": _first_line(skipped.get("message") or skipped.text)}
            )
        else:
            out["passed"].append(name)
    return out


def print_summary(summary: dict) -> None:
    """The counts, the passed tests by class, every failure with its message and the skips grouped by reason."""
    c = summary["counts"]
    print(f"\ntransformers {summary['transformers_version']} common tests against SpatialVLA: "
          f"{c['passed']} passed, {c['failed']} failed, {c['skipped']} skipped")  # fmt: skip
    if summary["stand_ins"]:
        print("stand-ins for files the sdist lacks:")
        for rel, reason in summary["stand_ins"].items():
            print(f"  {rel}: {reason}")
    by_class: dict[str, list[str]] = {}
    for name in summary["passed"]:
        cls, test = name.split("::", 1)
        by_class.setdefault(cls, []).append(test)
    print("passed:" if by_class else "passed: none")
    for cls, tests in by_class.items():
        print(f"  {cls} [{len(tests)}]: {', '.join(tests)}")
    print("failed:" if summary["failed"] else "failed: none")
    for item in summary["failed"]:
        print(f"  {item['name']}\n      {item['message']}")
    by_reason: dict[str, list[str]] = {}
    for item in summary["skipped"]:
        by_reason.setdefault(item["reason"], []).append(item["name"].split("::")[-1])
    print("skipped:" if by_reason else "skipped: none")
    for reason, names in sorted(by_reason.items(), key=lambda kv: -len(kv[1])):
        print(f"  [{len(names)}] {reason}\n      {', '.join(names)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=None,
                        help="folder for the sdist, the extracted tests and the reports "
                             "(default: <tmp>/spatialvla-transformers-common-<version>)")  # fmt: skip
    parser.add_argument("--sdist", type=Path, default=None, help="a local transformers-<version>.tar.gz")
    parser.add_argument(
        "--json", type=Path, default=None, help="summary path (default: <workdir>/summary.json)"
    )
    parser.add_argument("-k", dest="select", default=None, help="pytest -k expression")
    parser.add_argument("pytest_args", nargs="*", help="further pytest arguments (after --)")
    args = parser.parse_args(argv)

    version = transformers_version()
    workdir = (
        args.workdir or Path(tempfile.gettempdir()) / f"spatialvla-transformers-common-{version}"
    ).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    check_requirements()
    sdist = args.sdist.resolve() if args.sdist else download_sdist(version, workdir)
    source, extracted = extract_tests(sdist, workdir / "source")
    stand_ins = add_stand_ins(source)
    junit = workdir / "junit.xml"
    junit.unlink(missing_ok=True)
    returncode = run_pytest(source, junit, args.select, args.pytest_args)
    if not junit.is_file():
        print(f"pytest wrote no report (exit {returncode})", file=sys.stderr)
        return 2
    results = parse_junit(junit)
    summary = {
        "transformers_version": version,
        "sdist": str(sdist),
        "source": str(source),
        "test_module": str(TEST_MODULE.relative_to(REPO)),
        "from_sdist": [f for f in extracted if f.endswith(".py")],
        "stand_ins": stand_ins,
        "pytest_returncode": returncode,
        "counts": {k: len(v) for k, v in results.items()},
        **results,
    }
    out = args.json or workdir / "summary.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print_summary(summary)
    print(f"\nsummary written to {out}")
    return 1 if results["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
