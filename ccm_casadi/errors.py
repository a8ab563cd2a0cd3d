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


def command_status(main, argv=None) -> int:
    """Run a command line's ``main(argv)``: a :class:`CcmError` is one line on stderr, status 2.

    For the benchmarks' commands (the package's own commands catch their errors
    themselves), so that a wrong argument or an output that must not be
    replaced gives one line, not a traceback.

    Parameters
    ----------
    main : callable
        ``main(argv) -> int``.
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        ``main``'s status, or 2 after a :class:`CcmError`.
    """
    import sys

    try:
        return main(argv)
    except CcmError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
