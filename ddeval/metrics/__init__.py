"""Metrics: planning protocols (L2, collisions, boundaries), diversity, and perception metrics."""
