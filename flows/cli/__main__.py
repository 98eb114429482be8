"""``python -m flows.cli``: the same as ``dvse``."""

import sys

from flows.cli.app import main

sys.exit(main())
