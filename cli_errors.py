"""The one error contract of every ``spatialvla-*`` command and ``python -m spatialvla.train.*`` module.

A **user error** prints exactly one line ``<prog>: error: <message>`` on stderr and exits with status 2
(argparse's own convention, so a bad flag and a bad file look alike); no traceback. Set
``SPATIALVLA_DEBUG=1`` (or ``--debug`` on the commands whose options do not already have one, see
:data:`DEBUG_FLAG_COMMANDS`) to see the traceback as well (the status stays 2). Anything else is an
**internal error** (a bug): its traceback is printed and the status is 1, as Python does.

What counts as a user error (:func:`is_user_error`):

- ``ValueError`` (this package's input checks raise it, ``json.JSONDecodeError`` is one), ``TypeError``,
  ``KeyError`` and ``IndexError`` (a name or position that the input does not have);
- ``FileNotFoundError``, ``FileExistsError``, ``NotADirectoryError``, ``IsADirectoryError``,
  ``PermissionError`` (a path on the command line);
- ``FloatingPointError`` (``NonFiniteLossError``: training reached a NaN / inf loss);
- a missing optional extra (the ``ImportError`` of :func:`spatialvla.extras.require_extra`, which names the
  ``pip install`` to run);
- ``SystemExit`` with a message (``raise SystemExit("...")`` in a command): the message becomes the error
  line. ``SystemExit`` with a number (argparse's ``--help`` = 0, its usage errors = 2) passes unchanged.

``KeyboardInterrupt`` prints ``<prog>: interrupted`` and exits with 130. Library functions keep raising
ordinary exceptions; only the command wrappers (:func:`run_main`, :func:`console_entry`) apply this
contract. This module imports nothing heavy (no torch, no numpy) so ``--help`` stays fast.

The help side of the contract: :class:`DefaultsHelpFormatter` shows each option's default exactly once
(appended as ``(default: X)`` unless the help text already says what the default is).
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from importlib import import_module

__all__ = [
    "DEBUG_ENV",
    "DEBUG_FLAG",
    "DefaultsHelpFormatter",
    "USER_ERROR_TYPES",
    "console_entry",
    "debug_enabled",
    "error_message",
    "is_user_error",
    "run_main",
    "wants_help",
]

#: environment variable that shows the traceback of a user error (any value but "", "0", "false", "no")
DEBUG_ENV = "SPATIALVLA_DEBUG"
#: command-line flag with the same effect; removed from argv before the command parses it
DEBUG_FLAG = "--debug"
#: commands whose own options include ``--debug`` (transformers.TrainingArguments' ``--debug``): the flag
#: is theirs, only ``SPATIALVLA_DEBUG=1`` shows the traceback there
TRAINER_COMMANDS = ("python -m spatialvla.train.pretrain", "python -m spatialvla.train.finetune")

USER_ERROR_TYPES: tuple[type[BaseException], ...] = (
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    FileNotFoundError,
    FileExistsError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
    FloatingPointError,
)
_EXTRA_HINT = "pip install 'spatialvla["  # the text of every require_extra() ImportError


def debug_enabled(environ: dict | None = None) -> bool:
    """Whether ``SPATIALVLA_DEBUG`` asks for tracebacks of user errors."""
    value = (os.environ if environ is None else environ).get(DEBUG_ENV, "")
    return value.strip().lower() not in ("", "0", "false", "no", "off")


def is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` reports a problem with the command's input (see the module docstring)."""
    if isinstance(exc, ImportError):
        return _EXTRA_HINT in str(exc)
    return isinstance(exc, USER_ERROR_TYPES)


def error_message(exc: BaseException) -> str:
    """The text of ``exc`` for the error line: a ``KeyError``'s key without repr quotes, else ``str``;
    an exception without text gets its type name."""
    if isinstance(exc, KeyError) and exc.args and isinstance(exc.args[0], str):
        text = exc.args[0]
    else:
        text = str(exc)
    return text.strip() or type(exc).__name__


def wants_help(argv: Sequence[str]) -> bool:
    """Whether ``argv`` asks for ``-h`` / ``--help`` (before a ``--`` separator)."""
    for arg in argv:
        if arg == "--":
            return False
        if arg in ("-h", "--help"):
            return True
    return False


def _print_error(prog: str, message: str) -> None:
    sys.stdout.flush()
    print(f"{prog}: error: {message}", file=sys.stderr, flush=True)


def run_main(
    main: Callable[[list[str] | None], int | None], prog: str, argv: Sequence[str] | None = None
) -> int:
    """Run ``main(argv)`` under the error contract; returns the exit status (0, 1, 2, 130 or main's).

    Args:
        main: the command's ``main(argv)``; it raises ordinary exceptions for bad input.
        prog: the name in the error line (``spatialvla-stats``, ``python -m spatialvla.train.pretrain``).
        argv: the arguments (None: ``sys.argv[1:]``); ``--debug`` is taken out of them except for the
            Trainer commands (whose ``--debug`` is transformers').
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = debug_enabled()
    if prog not in TRAINER_COMMANDS and DEBUG_FLAG in args[: args.index("--") if "--" in args else None]:
        args.remove(DEBUG_FLAG)
        debug = True
    try:
        status = main(args)
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            return 0 if exc.code is None else exc.code
        if debug:
            traceback.print_exc()
        _print_error(prog, str(exc.code))
        return 2
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted", file=sys.stderr, flush=True)
        return 130
    except BaseException as exc:  # noqa: BLE001 - sorted into user and internal errors
        if not is_user_error(exc):
            raise  # a bug: Python prints the traceback, status 1
        if debug:
            traceback.print_exc()
        _print_error(prog, error_message(exc))
        return 2
    return 0 if status is None else int(status)


def console_entry(target: str, prog: str) -> Callable[[], int]:
    """A console-script function for ``"package.module:function"`` run under :func:`run_main`.

    The module is imported when the command runs, inside the contract (a missing extra is a one-line
    error), and nothing else is imported before (``--help`` stays cheap).
    """
    module_name, _, function_name = target.partition(":")

    def main(argv: Sequence[str] | None = None) -> int:
        def call(args: list[str]) -> int | None:
            return getattr(import_module(module_name), function_name)(args)

        return run_main(call, prog, argv)

    main.__name__ = main.__qualname__ = function_name
    main.__doc__ = f"Entry point of ``{prog}`` (``{target}`` under :mod:`spatialvla.cli_errors`)."
    return main


def help_states_default(help_text: str | None) -> bool:
    """Whether an option's help text already says what its default is (the word "default")."""
    return help_text is not None and "default" in help_text.lower()


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """argparse formatter: description and epilog as written; each option's help ends with
    ``(default: X)`` when it has a default worth showing (not None, not a flag's False, not suppressed)
    and its help does not already state one, so every default is shown once."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            help_states_default(text)
            or "%(default)" in text
            or default is None
            or default is argparse.SUPPRESS
            or isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
            or (default is False and action.nargs == 0)
            or not (action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE))
        ):
            return text
        if isinstance(default, (list, tuple)):  # argparse would show a Python list
            shown = " ".join(map(str, default)).replace("%", "%%") or "none"
        else:
            shown = "%(default)s"
        return f"{text} (default: {shown})".strip()
