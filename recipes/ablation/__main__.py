"""``python -m recipes.ablation``: see ``recipes/ablation/__init__.py``."""

import sys

from .cli import main

sys.exit(main())
