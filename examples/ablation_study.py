"""``python -m spatialvla.examples.ablation_study`` = ``python -m recipes.ablation`` (same options).

The ablation study lives in the repository's ``recipes/ablation/`` (beside ``examples/``, not in the
wheel); this entry point runs it from a clone.
"""

from __future__ import annotations

import sys
from pathlib import Path

CLONE = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    """Run ``recipes.ablation`` with ``argv``; a clear error where ``recipes/`` is absent (a wheel install)."""
    if not (CLONE / "recipes" / "ablation" / "cli.py").is_file():
        raise SystemExit(f"recipes/ablation is not in {CLONE}: run `python -m recipes.ablation` from a clone")
    if str(CLONE) not in sys.path:
        sys.path.append(str(CLONE))
    from recipes.ablation.cli import main as recipe_main

    return recipe_main(argv)


if __name__ == "__main__":
    sys.exit(main())
