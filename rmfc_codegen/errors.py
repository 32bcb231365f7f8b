"""The one error type for bad user input outside the derive stage (which has ArmError) and
the configuration (ConfigError). Its own module, so that every stage can raise it without
importing the command line, and `python -m rmfc_codegen.cli` sees the same class."""


class UserError(Exception):
    """A problem with the user's input: printed as one message, never as a traceback."""
