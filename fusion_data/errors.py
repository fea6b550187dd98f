"""The one error hierarchy of the project.

Library code raises these; the CLI prints the message on one line and exits 2
(``--debug`` shows the traceback). Messages name the file, topic, message index
or config key that was wrong and what was expected.
"""

from __future__ import annotations


class FusionError(Exception):
    """Base class of every error the project raises on purpose."""


class InputError(FusionError):
    """A file or recording given by the user is missing, unreadable or malformed."""


class ConfigError(FusionError):
    """A configuration file or option has an unknown key, a wrong type or a bad value."""


class StateError(FusionError):
    """An output already exists, a run cannot resume, or a step ran out of order."""


class Interrupted(FusionError):
    """The user stopped a long job (Ctrl-C or SIGTERM).

    The message says what was kept and how to continue (for example "stopped
    in epoch 5: runs/x/last.pt holds epoch 4; run the same command with
    --resume to continue"). The CLI prints it on one line and exits 130.
    """
