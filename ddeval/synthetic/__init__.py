"""The synthetic nuScenes-format dataset: city, traffic, sensors and the writer behind `ddeval make-synthetic`."""
