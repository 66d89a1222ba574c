"""One module per sub-command of `icnn-mpc`.

Each module exposes ``register(subparsers)``, which adds its parser and sets
``handler=run`` as a default, and ``run(args) -> int``, the exit status.
"""
