"""Data: nuScenes (real or synthetic) to infos and the GT cache, the camera Dataset and its transforms, samplers,
image-free batches, the feature cache and dataset summaries (the synthetic generator is :mod:`ddeval.synthetic`)."""
