"""The recipe's stages run the project's command-line tools as subprocesses; these start them."""

from __future__ import annotations

import os
import shlex
import subprocess
from concurrent.futures import ThreadPoolExecutor


def run_command(argv: list[str], env: dict | None = None) -> None:
    print("+", shlex.join(argv), flush=True)  # quoted: an instruction with spaces stays one argument
    subprocess.run(argv, check=True, env={**os.environ, **(env or {})})


def parallel(jobs: int, calls: list) -> list:
    """Run the zero-argument ``calls`` (each starts its own evaluation process) ``jobs`` at a time, in order."""
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        return list(pool.map(lambda call: call(), calls))
