"""``python -m graph_slam_backend.replay``, the documented entry point.

The code is in :mod:`graph_slam_backend.bags.replay`.
"""

import sys

from graph_slam_backend.bags.replay import *  # noqa: F401,F403  (the public names, for imports)
from graph_slam_backend.bags.replay import main

if __name__ == "__main__":
    sys.exit(main())
