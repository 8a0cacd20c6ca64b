"""teleop."""
