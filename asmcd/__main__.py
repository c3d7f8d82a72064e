"""``python -m asmcd``: the same as the ``asmcd`` console script."""

import sys

from asmcd.cli import main

sys.exit(main())
