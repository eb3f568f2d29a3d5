"""Command-line tools that need no ROS: ``optimize`` (g2o files) and ``demo``."""
