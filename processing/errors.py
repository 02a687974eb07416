"""The one base class of every error that means "this input is bad", not "this code is wrong".

The command line and the service turn a ``BadInput`` into a one-line reason (exit status 2,
or a 4xx response); anything else is a fault of flightmet and is reported as such.
"""


class BadInput(ValueError):
    """An input (file, archive, request, configuration) that cannot be processed as given."""
