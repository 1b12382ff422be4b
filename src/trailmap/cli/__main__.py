"""``python -m trailmap.cli``."""

import sys

from trailmap.cli import app

sys.exit(app())
