"""raptr's exceptions: one class per kind of library error, under :class:`RaptrError`.

Input and option errors are also :class:`ValueError`, file errors also :class:`OSError`, so
that code written for Python's own exceptions catches them too. One bad sample of a batch is
not an exception: its result carries the sample's error (:class:`raptr.SampleError`).
"""


class RaptrError(Exception):
    """Base of every error raptr raises."""


class ConfigError(RaptrError, ValueError):
    """A model config is missing a key or inconsistent."""


class WeightsError(RaptrError):
    """A weight file does not match its config: every offending tensor is listed."""


class InputError(RaptrError, ValueError):
    """An input has the wrong shape, dtype or values."""


class OptionsError(RaptrError, ValueError):
    """An option is out of its range (a threshold, a thread count, a batch size)."""


class CalibrationError(RaptrError):
    """A calibration is missing a value or has an unusable one."""


class FileError(RaptrError, OSError):
    """A file could not be read or written; ``filename`` names it."""


class EvaluationError(RaptrError):
    """An evaluation's parts do not belong together (another dataset, other settings)."""


class SampleFailedError(RaptrError):
    """One sample failed and stopped an evaluation run without ``skip_bad``."""


class CancelledError(RaptrError):
    """An evaluation was stopped by its progress callback."""


class RenderError(RaptrError):
    """A figure could not be drawn."""


class TensorError(RaptrError):
    """A tensor operation failed inside the engine (a bug, or an input past the checks)."""


class ForkError(RaptrError, RuntimeError):
    """An object made before ``fork()`` was used in the child, where its threads do not exist."""


__all__ = [
    "RaptrError",
    "ConfigError",
    "WeightsError",
    "InputError",
    "OptionsError",
    "CalibrationError",
    "FileError",
    "EvaluationError",
    "SampleFailedError",
    "CancelledError",
    "RenderError",
    "TensorError",
    "ForkError",
]
