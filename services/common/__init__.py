"""Code shared by every arcoord service: errors, geometry, trajectories, metrics, dataset formats."""
