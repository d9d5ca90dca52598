"""Anchor clustering (det / map / motion / plan) with files that carry their metadata."""
from ddeval.anchors.io import load_anchors
from ddeval.anchors.kmeans import kmeans

__all__ = ["kmeans", "load_anchors"]
