"""The one base of every error that bad input causes, in every layer."""


class InputError(ValueError):
    """Bad input: an option, a config key, a file, a value. The message names the option or
    key, the value and what is allowed; the command line prints it as one line (exit 2).

    The layers subclass it (`ArtifactError`, `ProfileError`, and through `ConfigInputError`
    the three configs' `synthesis.ConfigError`, `SweepInputError` and `TuneConfigError`), so a
    caller tells bad input from a bug by `isinstance(err, InputError)`: any other exception is
    a bug.
    """
