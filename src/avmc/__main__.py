"""``python -m avmc``: the ``avmc`` command (as ``python -m avmc.cli``)."""

import sys

from avmc.cli import main

sys.exit(main())
