"""``python -m toolkit.cli``: the evtool command line."""

from toolkit.cli import main

main()
