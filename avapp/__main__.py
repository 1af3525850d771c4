"""Entry point: ``python -m avapp`` (the same as the ``avapp`` console script)."""

from avapp.main import cli

cli()
