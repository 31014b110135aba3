"""The errors a user can fix, told apart from bugs.

Every entry point's bad input -- a wrong config value or flag, a missing or corrupt file (bundle,
checkpoint, shard, parameter vector, seed file), a malformed message -- raises a
:class:`UserError`; the `dualm` command prints it as one line and exits with status 2. Anything
else is a bug and keeps its traceback. The classes also derive from the builtin they refine
(``ValueError``, ``FileNotFoundError``), so library callers can catch those as before.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input the user can fix; the message names the problem in one line."""


class InvalidInput(UserError, ValueError):
    """A value, flag or file content that is wrong."""


class MissingFile(UserError, FileNotFoundError):
    """A file or folder the user named (or a command needs) does not exist."""


class StorageError(UserError, OSError):
    """A file cannot be written (a full disk, permissions): what was written before is intact."""
