"""``python -m flangecal``: the same command line as the ``flangecal`` console script."""

import sys

from .cli import main

sys.exit(main())
