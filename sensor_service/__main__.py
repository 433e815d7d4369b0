"""``python -m etpo.sensor_service ARGS`` is ``etpo sensor ARGS``."""

import sys

from etpo.cli import main

sys.exit(main(["sensor", *sys.argv[1:]]))
