"""`python -m server.cli`: the same as the `liverscan` command."""

import sys

from server.cli import main

sys.exit(main())
