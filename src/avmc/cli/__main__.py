"""``python -m avmc.cli``: the ``avmc`` command."""

import sys

from avmc.cli import main

sys.exit(main())
