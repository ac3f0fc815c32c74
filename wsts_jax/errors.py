"""The one exception type for bad input.

:class:`InputError` is raised where the user's input is wrong (a config value, a file, a flag, a dataset that does
not fit its environment); the message names what is wrong and what was expected. It is a ``ValueError``, so
callers that catch those keep working. The CLI prints it as one line; any other exception is a bug and keeps its
traceback.
"""


class InputError(ValueError):
    """Bad input; the message names the file, key, field, flag or value and what was expected."""
