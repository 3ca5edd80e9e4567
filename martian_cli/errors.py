"""The one exception type for bad user input.

Library code raises `UserError` with a single line that says what is wrong and how to fix it;
the CLI prints it and exits with code 2. Anything else escaping is a bug and keeps its traceback.
"""


class UserError(Exception):
    """Bad input from the user (a missing file, an out-of-range option, a malformed product)."""
