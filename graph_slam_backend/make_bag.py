"""``python -m graph_slam_backend.make_bag``, the documented entry point.

The code is in :mod:`graph_slam_backend.bags.simulated.make_bag`.
"""

import sys

from graph_slam_backend.bags.simulated.make_bag import *  # noqa: F401,F403  (the public names, for imports)
from graph_slam_backend.bags.simulated.make_bag import main

if __name__ == "__main__":
    sys.exit(main())
