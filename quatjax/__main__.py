"""`python -m quatjax ...` is the `quatjax` command (see `quatjax._cli`)."""

from ._cli import entry

if __name__ == "__main__":
    entry()
