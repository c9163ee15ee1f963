"""FIRE-VLA recipe."""
