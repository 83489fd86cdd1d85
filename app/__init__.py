"""cogrl: the FastAPI service and the cognitive framework (feature extraction, control, evaluation)."""
