"""DiffusionDrive's truncated-diffusion planning head on top of SparseDrive's motion planner (spec/model.md §3)."""
