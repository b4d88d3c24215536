"""Tasks: a scene, a cost (weights + targets) and metrics. They know nothing of the planner."""
