"""``python -m graph_slam_backend.demo``, the documented entry point.

The code is in :mod:`graph_slam_backend.tools.demo`.
"""

import sys

from graph_slam_backend.tools.demo import *  # noqa: F401,F403  (the public names, for imports)
from graph_slam_backend.tools.demo import main

if __name__ == "__main__":
    sys.exit(main())
