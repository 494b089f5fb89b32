"""``python -m hil.compose COMMAND ...``: the container helpers and the local runner.

The commands (``exec``, ``health``, ``conductor``, ``up``) are described in :mod:`hil.compose`.
"""

import sys

from hil.compose import main

sys.exit(main())
