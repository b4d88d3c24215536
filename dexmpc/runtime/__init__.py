"""Closing the loop: a plant, a planner, a task, at 30 Hz."""
