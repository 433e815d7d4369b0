"""``python -m etpo.observer_service ARGS`` is ``etpo observer ARGS``."""

import sys

from etpo.cli import main

sys.exit(main(["observer", *sys.argv[1:]]))
