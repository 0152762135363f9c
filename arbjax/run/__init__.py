"""A training run: its config and compiled program (`program`), and the folder that holds it (`folder`)."""
