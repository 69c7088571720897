"""``python -m evdispatch``: the command line (same as the ``evdispatch`` script)."""

import sys

from evdispatch.controller.cli import main

sys.exit(main())
