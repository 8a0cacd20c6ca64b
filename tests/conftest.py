"""Test-wide setup: importing :mod:`common` first pins BLAS to one thread before numpy loads."""

import common  # noqa: F401
