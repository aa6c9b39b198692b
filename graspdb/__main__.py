"""``python -m graspdb ...``: the same command as the ``graspdb`` console script."""

import sys

from graspdb.cli import main

sys.exit(main())
