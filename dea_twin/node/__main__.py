"""``python -m dea_twin.node [--ros-args ...]``: run the twin node."""
import sys

from .twin_node import main

sys.exit(main(sys.argv))
