"""``python -m sim_bridge``: the simulator process (see :mod:`sim_bridge.server`)."""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from sim_bridge.server import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
