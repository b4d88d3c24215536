"""Sampling-based planners. They see a rollout backend and a cost callable, never a task."""
