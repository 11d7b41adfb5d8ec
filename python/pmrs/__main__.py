"""``python -m pmrs``: the command line (see :mod:`pmrs.cli`)."""

import sys

from .cli import main

sys.exit(main())
