"""``python -m robustloc``: the same command as ``robustloc``."""

import sys

from robustloc.cli import main

sys.exit(main())
