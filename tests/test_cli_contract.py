"""The command-line contract of every ``spatialvla-*`` console script and ``python -m spatialvla.train.*``
module (``spatialvla.cli_errors``):

- a user error prints exactly ``<prog>: error: <message>`` on stderr, exits with status 2, no traceback;
  ``SPATIALVLA_DEBUG=1`` or ``--debug`` adds the traceback; an internal error keeps its traceback, status 1;
- ``--help`` imports no torch (and no transformers), shows each option's default exactly once, and the
  training commands' stored help equals their live ``HfArgumentParser`` help;
- ``spatialvla-eval --server`` runs the server-backed evaluation.

Each command runs as a subprocess the way pip's console script runs it (``sys.exit(function())`` with the
function named in ``pyproject.toml``), or as ``python -m``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

from spatialvla.cli_errors import DefaultsHelpFormatter, error_message, is_user_error, run_main

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
TRAIN_MODULES = (
    "spatialvla.train.pretrain",
    "spatialvla.train.finetune",
    "spatialvla.train.merge_lora",
    "spatialvla.train.stats",
    "spatialvla.train.dataset_cli",
    "spatialvla.train.arguments",
)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "100"}
ENV.pop("SPATIALVLA_DEBUG", None)
NOWHERE = "/nonexistent/spatialvla-cli-contract"

# a report of the modules loaded, printed after the command (stdout's last line)
_REPORT = "print(json.dumps({m: m in sys.modules for m in ('torch', 'transformers')}))"


def _script_code(name: str) -> str:
    """What pip's generated console script does for ``name`` (its ``pyproject.toml`` target)."""
    module, function = SCRIPTS[name].split(":")
    return (
        f"import json, sys\nfrom {module} import {function}\nsys.argv[0] = {name!r}\n"
        f"status = {function}()\nsys.stdout.flush()\n{_REPORT}\nsys.exit(status)"
    )


def _module_code(module: str) -> str:
    """``python -m module`` (runpy, as -m does) followed by the module report."""
    return (
        "import json, runpy, sys\nstatus = 0\ntry:\n"
        f"    runpy.run_module({module!r}, run_name='__main__', alter_sys=True)\n"
        "except SystemExit as exc:\n    status = exc.code if isinstance(exc.code, int) else 1\n"
        f"sys.stdout.flush()\n{_REPORT}\nsys.exit(status)"
    )


def run_command(command: str, *args: str, env: dict | None = None, timeout: float = 300):
    """(returncode, stdout without the report line, stderr, {torch, transformers: imported?})."""
    code = _module_code(command) if command.startswith("spatialvla.") else _script_code(command)
    proc = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        env=env or ENV,
        cwd=ROOT.parent,
        timeout=timeout,
    )
    lines = proc.stdout.rstrip("\n").splitlines()
    loaded = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}
    return proc.returncode, "\n".join(lines[:-1]), proc.stderr, loaded


def test_every_console_script_goes_through_the_contract():
    """The table below covers every script of pyproject.toml, each a ``spatialvla.cli`` wrapper."""
    assert set(SCRIPTS) == {case[0] for case in USER_ERRORS if not case[0].startswith("spatialvla.")}
    for name, target in SCRIPTS.items():
        assert target.startswith("spatialvla.cli:") and target.endswith("_command"), (name, target)
    mains = sorted(
        f"spatialvla.train.{p.stem}"
        for p in (ROOT / "train").glob("*.py")
        if re.search(r"^def main\(", p.read_text(), flags=re.M)
    )
    assert set(mains) <= set(TRAIN_MODULES), mains
    assert set(TRAIN_MODULES) <= {case[0] for case in USER_ERRORS}


# ---------------------------------------------------------------------------------------------- user errors
# (command, argv, prog of the error line, text the message must contain); each fails on its input before
# any real work (a missing file, an unknown name, a bad count)
USER_ERRORS = [
    ("spatialvla-grids", [f"{NOWHERE}.json", "--out", "o"], "spatialvla-grids", "STATS file not found"),
    ("spatialvla-config", ["no_such_config"], "spatialvla-config", "unknown config 'no_such_config'"),
    ("spatialvla-stats", [NOWHERE, "--out", "o"], "spatialvla-stats", NOWHERE),
    ("spatialvla-dataset", ["info", NOWHERE], "spatialvla-dataset", "is not a LeRobot v3 dataset"),
    ("spatialvla-demo", ["--policy", NOWHERE], "spatialvla-demo", "has no metaworld.json"),
    ("spatialvla-collect", ["--tasks", "reach", "--workers", "0", "--out", f"{NOWHERE}/c"],
     "spatialvla-collect", "workers must be >= 1"),
    ("spatialvla-eval", ["--policy", NOWHERE, "--tasks", "reach", "--out", f"{NOWHERE}/e"],
     "spatialvla-eval", "is none of these"),
    ("spatialvla-eval-remote", ["--policy", "expert", "--tasks", "reach", "--out", f"{NOWHERE}/e",
                                "--server", "ws://127.0.0.1:9", "--episodes", "0"],
     "spatialvla-eval-remote", "--episodes must be >= 1"),
    ("spatialvla-serve", [NOWHERE], "spatialvla-serve", NOWHERE),
    ("spatialvla.train.pretrain", ["--preset", "tiny", "--dataset", NOWHERE, "--output_dir", f"{NOWHERE}/r"],
     "python -m spatialvla.train.pretrain", "--preset tiny has no depth model"),
    ("spatialvla.train.finetune", ["--model", NOWHERE, "--dataset", NOWHERE, "--output_dir", f"{NOWHERE}/r"],
     "python -m spatialvla.train.finetune", NOWHERE),
    ("spatialvla.train.merge_lora", ["--adapter", NOWHERE, "--out", f"{NOWHERE}/m"],
     "python -m spatialvla.train.merge_lora", "no adapter_config.json"),
    ("spatialvla.train.stats", [NOWHERE, "--out", "o"], "spatialvla-stats", NOWHERE),
    ("spatialvla.train.dataset_cli", ["info", NOWHERE], "spatialvla-dataset", "is not a LeRobot v3 dataset"),
    ("spatialvla.train.arguments", [], "python -m spatialvla.train.arguments", "pass --write-help"),
]  # fmt: skip


@pytest.mark.parametrize("command, argv, prog, needle", USER_ERRORS, ids=[c[0] for c in USER_ERRORS])
def test_a_user_error_is_one_line_and_status_2(command, argv, prog, needle):
    status, _, err, _ = run_command(command, *argv)
    assert status == 2, err
    assert "Traceback" not in err, err
    error_lines = [line for line in err.splitlines() if line.startswith(f"{prog}: error: ")]
    assert len(error_lines) == 1, err
    assert needle in error_lines[0], err
    assert err.rstrip("\n").splitlines()[-1] == error_lines[0]  # the last thing printed
    assert not Path(NOWHERE).exists()


def test_debug_env_var_and_flag_show_the_traceback_and_keep_status_2():
    for env, extra in (({**ENV, "SPATIALVLA_DEBUG": "1"}, ()), (ENV, ("--debug",))):
        status, _, err, _ = run_command("spatialvla-dataset", "info", NOWHERE, *extra, env=env)
        assert status == 2
        assert "Traceback (most recent call last)" in err and "FileNotFoundError" in err
        assert err.rstrip("\n").splitlines()[-1].startswith("spatialvla-dataset: error: ")


def test_an_internal_error_keeps_its_traceback_and_status_1():
    code = (
        "import sys\nfrom spatialvla.cli_errors import run_main\n"
        "def main(argv):\n    raise RuntimeError('a bug, not an input problem')\n"
        "sys.exit(run_main(main, 'prog'))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV)
    assert proc.returncode == 1
    assert "Traceback" in proc.stderr and "RuntimeError: a bug" in proc.stderr
    assert "prog: error:" not in proc.stderr


def test_run_main_sorts_errors(capsys):
    def raising(exc):
        def main(argv):
            raise exc

        return main

    assert run_main(raising(KeyError("'x' is not a feature")), "p", []) == 2
    assert capsys.readouterr().err == "p: error: 'x' is not a feature\n"  # no repr quotes added
    assert run_main(raising(SystemExit("a message")), "p", []) == 2
    assert capsys.readouterr().err == "p: error: a message\n"
    assert run_main(raising(SystemExit(0)), "p", []) == 0  # --help
    assert run_main(raising(SystemExit(3)), "p", []) == 3
    assert run_main(lambda argv: None, "p", []) == 0
    seen = []
    assert run_main(seen.append, "p", ["a", "--", "--debug"]) == 0
    assert seen == [["a", "--", "--debug"]]  # --debug after -- is an argument, not the flag
    with pytest.raises(ZeroDivisionError):
        run_main(raising(ZeroDivisionError("bug")), "p", [])
    assert is_user_error(ImportError("x needs the [plot] extra: pip install 'spatialvla[plot]'"))
    assert not is_user_error(ImportError("cannot import name 'f' from 'm'"))
    assert not is_user_error(RuntimeError("x")) and is_user_error(FileNotFoundError("f"))
    assert error_message(ValueError()) == "ValueError"


def test_pretrain_keeps_the_trainers_own_debug_option():
    """transformers' TrainingArguments has a ``--debug`` option: the training commands leave it alone."""
    seen = []
    assert (
        run_main(lambda argv: seen.append(argv), "python -m spatialvla.train.pretrain", ["--debug", "x"]) == 0
    )
    assert seen == [["--debug", "x"]]
    assert run_main(lambda argv: seen.append(argv), "spatialvla-stats", ["--debug", "x"]) == 0
    assert seen[-1] == ["x"]


# ---------------------------------------------------------------------------------------------- --help
HELP_COMMANDS = [*SCRIPTS, *TRAIN_MODULES]
HELP_NEEDLES = {  # a line each help must show (the point of each fix)
    "spatialvla-eval": "--api-key KEY",
    "spatialvla-eval-remote": "--server SERVER",
    "spatialvla-stats": "--no-plot",
    "spatialvla.train.pretrain": "`last`: the newest complete checkpoint",
    "spatialvla.train.finetune": "`last`: the newest complete checkpoint",
}
_DEFAULT_WORD = re.compile(r"(?<![-\w])default\b", re.I)  # says something about a default
# states a default value: "(default: 5)", "(default 1: ...)", "default: the preset's"; transformers' prose
# ("If `None` (default), ... the organization's default is private") states one once too
_DEFAULT_STATED = re.compile(r"\(default\b|(?<![(\w-])default:", re.I)


def option_helps(text: str) -> dict[str, str]:
    """{option line: its help text} of an argparse ``--help``: each option's first line (``  -x, --xx ...``)
    and the deeper-indented lines that follow, with the option strings themselves left out."""
    blocks: dict[str, str] = {}
    current = None
    for line in text.splitlines():
        if re.match(r"^  {1,4}-", line):
            head, _, rest = line.strip().partition("  ")
            current = head
            blocks[current] = rest.strip()
        elif current is not None and line.startswith(" " * 8) and line.strip():
            blocks[current] = f"{blocks[current]} {line.strip()}".strip()
        else:
            current = None
    return blocks


@pytest.mark.parametrize("command", HELP_COMMANDS)
def test_help_is_fast_imports_no_torch_and_shows_each_default_once(command):
    status, out, err, loaded = run_command(command, "--help")
    assert status == 0, err
    assert out.startswith("usage: "), out[:200]
    assert loaded == {"torch": False, "transformers": False}, loaded
    helps = option_helps(out)
    assert len(helps) >= 1
    doubled = {opt: h for opt, h in helps.items() if len(_DEFAULT_STATED.findall(h)) > 1}
    assert not doubled, doubled
    if command in HELP_NEEDLES:
        assert HELP_NEEDLES[command] in out


def test_convert_help_shows_the_source_layout_table_it_points_to():
    status, out, err, loaded = run_command("spatialvla-dataset", "convert", "--help")
    assert status == 0 and not loaded["torch"], err
    assert "layout: the table below" in out
    table = out[out.index("source layout") :]
    for key in ("``image``", "``action``", "``instruction``", "``depth_m``", "``depth_mm``", "``intrinsic``"):
        assert key in table


def test_eval_with_a_server_is_the_server_backed_evaluation():
    """``spatialvla-eval --server URL`` goes to spatialvla.serve.sim_client (whose parser has --server);
    without it the in-process evaluation answers (whose help points to --server)."""
    status, out, err, _ = run_command("spatialvla-eval", "--server", "ws://127.0.0.1:9", "--help")
    assert status == 0, err
    assert "--server SERVER" in out
    status, out, _, _ = run_command("spatialvla-eval", "--help")
    assert "--server SERVER" not in out and "--server ws://HOST:PORT [--api-key KEY]" in out


def _argparse_parsers() -> dict[str, argparse.ArgumentParser]:
    from spatialvla import cli
    from spatialvla.examples import demo
    from spatialvla.serve import server, sim_client
    from spatialvla.sim import collect, evaluate
    from spatialvla.train import dataset_cli, merge_lora, stats

    parsers = {
        "spatialvla-grids": cli._grids_parser(),
        "spatialvla-config": cli._config_parser(),
        "spatialvla-stats": stats.build_parser(),
        "spatialvla-demo": demo.build_parser(),
        "spatialvla-collect": collect.build_parser(),
        "spatialvla-eval": evaluate.build_parser(),
        "spatialvla-eval-remote": sim_client.build_parser(),
        "spatialvla-serve": server.build_parser(),
        "merge_lora": merge_lora.build_parser(),
    }
    top = dataset_cli.build_parser()
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    parsers |= {f"spatialvla-dataset {name}": p for name, p in sub.choices.items()}
    return parsers


def _expanded_help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    formatter = parser._get_formatter()
    return formatter._expand_help(action) if action.help else ""


def _check_defaults(parser: argparse.ArgumentParser, where: str) -> list[str]:
    """Problems: an option whose default is not shown in its help, or is shown twice."""
    problems = []
    for action in parser._actions:
        if (
            isinstance(action, (argparse._HelpAction, argparse._SubParsersAction))
            or not action.option_strings
        ):
            continue
        text = _expanded_help(parser, action)
        flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
        shown_needed = not flag and action.default not in (None, argparse.SUPPRESS)
        if len(_DEFAULT_STATED.findall(text)) > 1 or (shown_needed and not _DEFAULT_WORD.search(text)):
            problems.append(f"{where} {action.option_strings[0]}: {text!r} (default {action.default!r})")
    return problems


def test_every_argparse_option_with_a_default_shows_it_exactly_once():
    problems = [p for where, parser in _argparse_parsers().items() for p in _check_defaults(parser, where)]
    assert not problems, "\n".join(problems)


def test_defaults_formatter_adds_the_default_once(capsys):
    p = argparse.ArgumentParser(prog="x", formatter_class=DefaultsHelpFormatter)
    p.add_argument("--n", type=int, default=5, help="count")
    p.add_argument("--m", type=int, default=5, help="count (default: five)")
    p.add_argument("--k", default=None, help="key")
    p.add_argument("--flag", action="store_true", help="a switch")
    p.add_argument("--items", nargs="+", default=["a", "b"], help="items")
    helps = option_helps(p.format_help())
    assert helps["--n N"] == "count (default: 5)"
    assert helps["--m M"] == "count (default: five)"
    assert helps["--k K"] == "key" and helps["--flag"] == "a switch"
    assert helps["--items ITEMS [ITEMS ...]"] == "items (default: a b)"


def test_training_help_stored_copy_equals_the_live_parser_and_shows_defaults_once():
    """The stored ``--help`` (printed without importing transformers) is the live HfArgumentParser's,
    when it was generated for these versions; otherwise the live parser answers ``--help``."""
    from spatialvla.train import arguments, help_texts

    current = {**arguments.help_versions(), "columns": arguments.HELP_COLUMNS}
    for prog in arguments.TRAINING_COMMANDS:
        live = arguments.live_help(prog)
        if help_texts.GENERATED_FOR == current:
            assert arguments.stored_help(prog) == live, (
                f"{prog}: train/help_texts.py is stale: run python -m spatialvla.train.arguments --write-help"
            )
        else:
            assert arguments.stored_help(prog) is None
        module = __import__(arguments.TRAINING_COMMANDS[prog], fromlist=["argument_types"])
        parser = arguments.training_parser(module.argument_types(), prog, module.DESCRIPTION)
        problems = _check_defaults(parser, prog)
        assert not problems, "\n".join(problems)
        assert "(default: None) (default" not in live


# ---------------------------------------------------------------------------------------------- stats
def _small_dataset(tmp_path: Path) -> Path:
    from spatialvla.lerobot_io import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path / "ds", lengths=[12, 10], height=16, width=16, fps=10, seed=0)


def test_stats_without_matplotlib_skips_the_plot_with_a_note_and_succeeds(tmp_path):
    root = _small_dataset(tmp_path)
    out = tmp_path / "stats"
    code = (
        "import sys\nsys.modules['matplotlib'] = None  # as if the [plot] extra were not installed\n"
        "from spatialvla.cli import stats_command\nsys.argv[0] = 'spatialvla-stats'\n"
        f"sys.exit(stats_command([{str(root)!r}, '--out', {str(out)!r}]))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr
    notes = [line for line in proc.stderr.splitlines() if "note:" in line]
    assert len(notes) == 1 and "matplotlib" in notes[0] and "spatialvla[plot]" in notes[0]
    assert sorted(p.name for p in out.iterdir()) == ["gaussians.json", "statistics.json"]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["plot"] is None


def test_stats_no_plot_writes_no_picture_and_no_note(tmp_path, capsys):
    from spatialvla.train import stats

    out = tmp_path / "stats"
    assert stats.main([str(_small_dataset(tmp_path)), "--out", str(out), "--no-plot"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["gaussians.json", "statistics.json"]
    assert "note:" not in capsys.readouterr().err
