"""The rclpy tier: the node (glue only), its worker thread, the log bridge and ``main``."""
