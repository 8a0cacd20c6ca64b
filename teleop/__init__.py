"""teleop: the command line of the bilateral teleoperation stack.

Importing it pins the BLAS libraries to one thread before numpy loads: the 10x10 matrix exponentials of a
contact switch take ~15 us single-threaded but milliseconds when OpenBLAS spreads them over busy cores.
"""

import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
