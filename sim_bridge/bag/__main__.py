"""``python -m sim_bridge.bag``: the ``laser-bag`` CLI."""

import sys

from sim_bridge.bag.cli import main

sys.exit(main())
