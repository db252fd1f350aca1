"""Errors of the experiments package: every bad scene, option or result file is an `ExperimentError`."""


class ExperimentError(ValueError):
    """Bad input to an experiment: a scene, a command-line option, a method name."""
