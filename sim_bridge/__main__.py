"""``python -m sim_bridge``: the same as the ``sim-bridge`` console script."""
import sys

from .cli import main

sys.exit(main())
