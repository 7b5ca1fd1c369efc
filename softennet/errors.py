"""Errors a user can act on: the CLI prints their message (no traceback) and exits 2."""


class UserError(Exception):
    """Base of every error caused by bad input (a file, key or value), with a message naming it."""


class DataError(UserError):
    """Bad or missing data on disk; the message names the file."""
