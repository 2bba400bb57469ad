"""``python -m facemorph``: the command line (see :mod:`facemorph.cli`)."""

import sys

from .cli import main

sys.exit(main())
