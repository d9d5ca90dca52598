"""ddeval: open-loop evaluation of end-to-end driving planners on nuScenes, in pure PyTorch."""
__version__ = "0.1.0"
