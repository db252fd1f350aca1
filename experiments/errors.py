"""Errors of the experiments package: every bad scene, option or result file is an `ExperimentError`."""

from steinswarm.errors import SteinswarmError


class ExperimentError(SteinswarmError, ValueError):
    """Bad input to an experiment: a scene, a command-line option, a method name."""
