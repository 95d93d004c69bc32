"""``python -m sgtool``: the same command line as the ``sgtool`` entry point."""

from sgtool.cli import main

if __name__ == "__main__":
    main()
