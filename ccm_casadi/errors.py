"""Exception hierarchy of ccm_casadi.

Every error the package raises on purpose derives from :class:`CcmError`, so a
caller can catch one type. The command line turns these into one-line messages
and exit status 2.
"""


class CcmError(Exception):
    """Base class of every error raised by ccm_casadi."""


class ScenarioError(CcmError, ValueError):
    """A scenario file is malformed, incomplete or inconsistent with its model."""


class ModelError(CcmError, ValueError):
    """A plant model cannot be loaded or returns the wrong shapes."""


class SolverError(CcmError, RuntimeError):
    """A numerical solver failed in a way the caller must know about."""


class CacheError(CcmError, ValueError):
    """A saved metric does not belong to the problem and design asked for."""


class VerificationError(CcmError, ValueError):
    """A model or metric cannot be bounded by the verifier (e.g. an unsupported operation)."""


class BuildError(CcmError, RuntimeError):
    """The C compiler is missing or fails on the generated controller."""


class ConfigError(CcmError, ValueError):
    """A settings object was given a value it cannot work with."""
