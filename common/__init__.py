"""common: the pure core shared by both sides (plants, sensors, laws, messages, parameters) and its runtime.

Importing it pins the BLAS libraries to one thread unless the environment says otherwise (``setdefault``),
before numpy loads: every entry point (``teleop``, ``python -m master|slave|link``, the tests) imports this
package first. The 10x10 matrix exponentials of a contact switch take ~15 us single-threaded but milliseconds
when OpenBLAS spreads them over busy cores, which a 10 kHz loop cannot afford.
"""

import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
