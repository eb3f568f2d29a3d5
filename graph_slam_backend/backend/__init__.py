"""The ROS-free back-end: pose graph, configuration table and session driver.

The back-end grows the pose graph from odometry and loop closures, optimizes it, saves and
resumes it; the package also holds the configuration table and the session driver that both
the rclpy node and bag replay run on.
"""
