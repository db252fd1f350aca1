"""The root of every error steinswarm raises on purpose.

Each package keeps its own errors in its own `errors` module, all under `SteinswarmError`, so a caller can catch
one class and the `steinswarm` command maps any of them to a one-line message on stderr and exit status 2:

    SteinswarmError
      GraphError (runtime.errors; also a ValueError)            bad factor graph, potential or inference option
      AgentError (agent.errors)                                  ConfigError, SummaryError
      BridgeError (bridge)                                       ProtocolError, UsageError, client and server errors
      HwError (hw.errors)                                        ConfigError, CommandError, PoseTimeout, AdapterClosed,
                                                                 LcmGenMissing (hw.regen_types)
      SimHwError (sim_hw.errors)                                 SimConfigError
      ExperimentError (experiments.errors; also a ValueError)    SceneError, PerceptionError
      CommandLineError (steinswarm.errors; also a ValueError)    a command-line argument out of range

This module imports nothing, so `bridge/` and `hw/` can use it without torch.
"""


class SteinswarmError(Exception):
    """Base of every error raised on purpose by steinswarm's packages."""


class CommandLineError(SteinswarmError, ValueError):
    """A command-line argument outside its range; the message says what was expected."""
