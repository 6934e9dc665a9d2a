"""User-facing errors: one line, names the problem, non-zero exit from the CLI."""


class SVBenchError(Exception):
    """An error caused by the user's input or environment (not a bug).

    The CLI prints ``sv-bench: error: <message>`` and exits with status 2,
    without a traceback. Messages name the file, field and value at fault.
    """


class RobotError(SVBenchError):
    """A robot description cannot be used (URDF, mesh, chain, limits)."""


class DatasetError(SVBenchError):
    """A dataset is missing, unreadable, tampered with or does not fit the request."""


class ConfigError(SVBenchError):
    """A configuration value or CLI argument is invalid."""


REASON_LIMIT = 2000  # characters of a failure reason kept in a run's tag


def failure_reason(exc: BaseException, prefix: str = "") -> str:
    """The one text every run and outcome records for an exception: ``[prefix]Type: message``, bounded."""
    return f"{prefix}{type(exc).__name__}: {exc}"[:REASON_LIMIT]
