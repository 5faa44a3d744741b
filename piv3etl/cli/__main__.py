"""``python -m piv3etl.cli``: the command line without its console script."""

from piv3etl.cli import app

app()
