"""The one exception hierarchy of datafarm.

Every error a user can cause (bad input files, bad arrays, bad configs) is a
`DatafarmError`; the CLI turns it into a one-line message and a non-zero exit.
`assert` is kept for internal invariants only.
"""

from __future__ import annotations


class DatafarmError(Exception):
    """Base class of every error datafarm raises on purpose."""


class InputError(DatafarmError, ValueError):
    """An array or argument has the wrong shape, dtype or value."""


class ConfigError(DatafarmError, ValueError):
    """A configuration value is out of range or inconsistent."""


class DataError(DatafarmError):
    """A file or dataset on disk is malformed (names the file, episode or field)."""


class AssetError(DatafarmError):
    """A robot or scene asset (mesh, MJCF) cannot be found or loaded."""


class BundleVersionError(DataError):
    """A saved bundle was written by an incompatible format version."""


class PlanningError(DatafarmError):
    """The planner could not produce a feasible plan (carries a failure reason)."""


class OutputError(DatafarmError, OSError):
    """An output file or folder cannot be written, or may not be (names the path)."""


class RunInterruptedError(DatafarmError):
    """The user interrupted a run (Ctrl-C); the CLI exits 130 (128 + SIGINT) with this message."""


class PolicyError(DatafarmError):
    """A policy failed during a rollout: its server is gone or answered with an error, or its
    action chunk has the wrong shape or non-finite values (an evaluation records the trial as
    failed with this message and goes on)."""


class TrainingError(DatafarmError):
    """Model training could not finish: a training process died before the result was
    committed (names the process and its signal or exit code)."""
