"""Experiment configs (one per file, ``get_config(arg=None)``) and the runner ``experiments.run``."""
