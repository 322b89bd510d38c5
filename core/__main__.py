"""``python -m core``: the command line of core.cli."""

import sys

from .cli import main

sys.exit(main())
