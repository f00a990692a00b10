"""``python -m sdnloop``: the command line (:mod:`sdnloop.app.cli`)."""

import sys

from sdnloop.app.cli import main

sys.exit(main())
