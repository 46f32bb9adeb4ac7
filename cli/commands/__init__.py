"""One module per ``sdprior`` sub-command.

Each module defines ``register(subparsers)``, which adds its parser and sets ``func`` (a callable taking
the parsed arguments and returning the exit status). :mod:`cli.sdprior` discovers the modules here, so a
new command is a new file.
"""
