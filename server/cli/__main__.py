"""``python -m server.cli ARGS``: the same as ``ufg ARGS``."""

import sys

from server.cli import main

sys.exit(main())
