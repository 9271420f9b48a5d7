"""Training UniPR-3D: settings, what trains, the sharded step, checkpoints, data, mining and the run loop."""
