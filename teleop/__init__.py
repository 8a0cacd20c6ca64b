"""teleop: the command line of the bilateral teleoperation stack (``teleop``; see teleop/cli.py).

It imports :mod:`common` first, which pins BLAS to one thread before numpy loads.
"""

import common  # noqa: F401
