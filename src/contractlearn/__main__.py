"""``python -m contractlearn``: the command-line tool, as ``contractlearn``."""

from .cli import main

if __name__ == "__main__":
    main()
