"""The one exception hierarchy of dynest.

::

    DynestError (Exception)
    ├── ConfigError (DynestError, ValueError)   bad or unknown configuration key / value
    └── InputError (DynestError, ValueError)    bad data from a link, a log or a file

Every error names what was wrong (the config key path, the message field) so that the
operator can fix it without reading code.
"""

from __future__ import annotations

__all__ = ["DynestError", "ConfigError", "InputError"]


class DynestError(Exception):
    """Base class of every error dynest raises on purpose."""


class ConfigError(DynestError, ValueError):
    """A configuration file or section is malformed: the message names the key path."""


class InputError(DynestError, ValueError):
    """Input from a link, log or parameter file is malformed."""
