"""Sensing as on the real robot: motion-capture markers on the ball and the tracker that turns a
marker cloud into the ball's centre and velocity (the paper: 28 reflective markers, a RANSAC
sphere fit, the planner's simulation fed the ball position at 30 Hz)."""
