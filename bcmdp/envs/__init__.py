"""Environment families. Each module imports its simulator itself; ``bcmdp.envs`` imports none."""
