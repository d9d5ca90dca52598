"""ddeval_plugins: the models (method side). Installed as `ddeval_plugins`; may import ddeval, never the reverse."""
