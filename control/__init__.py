"""The control plane: the Redis coordination of a run, process supervision, and `bicnet up` / `bicnet ui`."""
