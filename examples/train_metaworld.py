"""``python -m spatialvla.examples.train_metaworld`` = ``python -m recipes.metaworld`` (same options).

The MetaWorld reproduction recipe lives in the repository's ``recipes/metaworld/`` (beside ``examples/``,
not in the wheel); this entry point runs it from a clone.
"""

from __future__ import annotations

import sys
from pathlib import Path

CLONE = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    """Run ``recipes.metaworld`` with ``argv``; a clear error where ``recipes/`` is absent (a wheel install)."""
    if not (CLONE / "recipes" / "metaworld" / "cli.py").is_file():
        raise SystemExit(
            f"recipes/metaworld is not in {CLONE}: run `python -m recipes.metaworld` from a clone"
        )
    if str(CLONE) not in sys.path:
        sys.path.append(str(CLONE))
    from recipes.metaworld.cli import main as recipe_main

    return recipe_main(argv)


if __name__ == "__main__":
    sys.exit(main())
