"""Experiments: training, evaluation and transfer jobs, each one pure function of a config."""
