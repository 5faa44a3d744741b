"""``python -m piv3etl.cli``: the command line without its console script."""

from piv3etl.cli import app

if __name__ == "__main__":  # importing the module (as the package walk of the tests does) runs nothing
    app()
