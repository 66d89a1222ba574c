"""``python -m service.cli``: the ``icnn-mpc`` command without the installed entry point."""

import sys

from service.cli import main

sys.exit(main())
