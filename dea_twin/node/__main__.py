"""``python -m dea_twin.node [--ros-args ...]``: run the twin node."""
import sys

from .process import main

sys.exit(main(sys.argv))
