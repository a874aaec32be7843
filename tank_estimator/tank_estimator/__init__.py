"""Offset-free state and disturbance estimation for the conical tank (no rclpy)."""
