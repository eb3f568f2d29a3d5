"""The ROS-free back-end: grows the pose graph from odometry and loop closures, optimizes it,
saves and resumes it; the configuration table; the session driver that both the rclpy node
and bag replay run on.
"""
