"""Data: nuScenes (real or synthetic) to infos and the GT cache, dataset summaries, the synthetic generator."""
