"""The one error type for bad input (files, scenes, trajectories, parameters).

Every refusal of bad input raises a subclass of :class:`InputError` whose message names the file
and the problem; the command-line tool prints it and exits with status 2, never a traceback.
"""


class InputError(ValueError):
    """Input that the workstation refuses, with a message fit for the user."""
