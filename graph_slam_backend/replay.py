"""``python -m graph_slam_backend.replay``, the documented entry point.

The replay is :mod:`graph_slam_backend.bags.replay.replay`; its command line
:mod:`graph_slam_backend.bags.replay.replay_cli`.
"""

import sys

from graph_slam_backend.bags.replay.replay import *  # noqa: F401,F403  (the public names, for imports)
from graph_slam_backend.bags.replay.replay_cli import main

if __name__ == "__main__":
    sys.exit(main())
