"""Recorded ROS bags in, depth topics out (``dbstereo bag``), without a ROS installation. Torch-free."""
