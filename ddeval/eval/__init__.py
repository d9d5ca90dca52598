"""Evaluation side of ddeval: the predictions file, published reference rows and comparison tables."""
from ddeval.eval.predictions import Predictions, load_predictions, make_meta, write_predictions

__all__ = ["Predictions", "load_predictions", "make_meta", "write_predictions"]
