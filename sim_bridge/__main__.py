"""``python -m sim_bridge``: the simulator process (see :mod:`sim_bridge.server`)."""

import os
import sys

# One BLAS thread (see flightctl/cli.py): before numpy's first import, which sizes the pool.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from sim_bridge.server import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
