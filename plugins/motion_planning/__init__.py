"""Stage 2 of SparseDrive: the parallel motion planner head (instance queue, interaction layers, motion and planning
outputs, targets, losses and the collision-aware planning decoder), on top of `ddeval_plugins.sparse_perception`."""
