"""``python -m etpo.design_tool`` is ``etpo design``."""

import sys

from etpo.cli import main

sys.exit(main(["design", *sys.argv[1:]]))
