"""Conical liquid storage tank: the physical model and its simulator (no rclpy)."""
