"""``python -m recipes.metaworld``: see ``recipes/metaworld/__init__.py``."""

import sys

from .cli import main

sys.exit(main())
