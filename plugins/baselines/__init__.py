"""Sensor-free planners: constant velocity, GT oracle and an AD-MLP-style ego-status MLP."""
