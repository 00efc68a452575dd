"""Thin rclpy nodes: convert messages, call the science core, publish (one process each)."""
