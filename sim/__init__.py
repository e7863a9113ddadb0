"""MuJoCo side of the toolkit: tabletop scenes (the data engine's built-in scene source); the
ARX5 arm, tasks and policy rollouts build on the same MJCF assets under sim/assets/."""
