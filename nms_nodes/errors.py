"""The one error hierarchy of nms: every error a user can cause is an :class:`NmsError`.

The CLI catches this one class and prints its message (one line) with ``exit_code``.
"""

from __future__ import annotations

__all__ = ['AnalysisError', 'BagError', 'CdrError', 'ConfigError', 'DeviceError', 'DeviceLost',
           'EmgDropout', 'ExperimentError',
           'GraphError', 'IdentificationError', 'NmsError', 'ParamError', 'RecordsError',
           'SequenceError', 'WebError']


class NmsError(Exception):
    """Base of every nms error; the message is one line meant for the user."""

    exit_code = 2  # invalid input: nothing was started or written


class ConfigError(NmsError, ValueError):
    """Invalid configuration (experiment, subject or node parameters, paths)."""


class DeviceError(ConfigError):
    """A person's input device (a joystick) cannot be found, opened or read; the message
    names the device string."""


class DeviceLost(DeviceError):
    """The joystick went away (unplugged, detached) while it was in use."""


class WebError(ConfigError):
    """A display cannot be served (its port taken, its address unknown)."""


class ParamError(ConfigError):
    """A node parameter is invalid; the message names the node, key and value."""

    key: str | None = None  # the parameter, where one is to blame


class BagError(NmsError, ValueError):
    """A bag cannot be read, repaired or exported."""


class CdrError(NmsError, ValueError):
    """Bytes that are not a serialised std_msgs/Float64MultiArray of the expected layout."""


class RecordsError(NmsError, ValueError):
    """Records that do not fit the topic contract (wrong size, non-monotonic ticks)."""


class IdentificationError(NmsError, ValueError):
    """The data cannot be identified."""


class AnalysisError(IdentificationError):
    """Data that cannot be analysed (a session file, the paths given, the output)."""


class ExperimentError(NmsError, RuntimeError):
    """A run could not be completed (its bag is closed and its reason recorded)."""

    exit_code = 1


class EmgDropout(ExperimentError):
    """An EMG stream stopped delivering during a run (or a replayed recording ended)."""


class GraphError(NmsError, RuntimeError):
    """A node, topic or service is not on the running graph, or does not answer."""


class SequenceError(NmsError, RuntimeError):
    """A record arrived out of order or was lost (tick gap) inside the node graph."""
