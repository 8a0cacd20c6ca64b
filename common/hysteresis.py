"""Rate-independent Bouc-Wen hysteresis on the PEA's voltage (stand-in for A.2.5-A.2.6).

The thesis leaves the hysteresis function H unspecified (A.2.6, citing a voltage-charge model). We read
(A.2.5) as ``u_in = u_h + u_p``: part of the applied voltage is spent on the hysteresis, the rest drives the
piezo. The hysteresis voltage follows the Bouc-Wen law with exponent n = 1,

    dh = alpha du - beta |du| h - gamma du |h|,

which is rate independent, so it can be integrated exactly along a voltage jump ``du`` (the input is held
between samples, so every change happens as a jump at a sample instant). Along a jump of sign ``s`` and while
``h`` keeps its sign, ``dh/dv = s alpha - kappa h`` with ``v = |du|`` and ``kappa = beta + gamma s sgn(h)``,
whose solution is ``h(v) = s alpha / kappa + (h0 - s alpha / kappa) exp(-kappa v)``; a sign change of ``h``
inside the jump is located in closed form and the integration continues with the new ``kappa``.

With the defaults in :class:`common.plants.PEAParams` (alpha = 0.36, beta = 0.016 1/V) a 1 Hz, 0-150 V sine
gives a loop whose widest point is about 17 % of the output range (see tests), the thesis's 15-20 %.
"""

from __future__ import annotations

import math

from common.jit import kernel


@kernel(forceinline=True)
def bouc_wen_advance(alpha, beta, gamma, h, du):
    """Hysteresis voltage after the input changes by ``du`` volts (exact along the jump; module docstring)."""
    if du == 0.0:
        return h
    s = 1.0 if du > 0.0 else -1.0
    v = abs(du)
    a = alpha
    for _ in range(2):
        sh = 1.0 if h > 0.0 else (-1.0 if h < 0.0 else s)
        kappa = beta + gamma * s * sh
        if kappa <= 0.0:  # gamma = -beta on this branch: no saturation, h grows linearly
            return h + s * a * v
        hs = s * a / kappa
        h_new = hs + (h - hs) * math.exp(-kappa * v)
        # does h cross zero inside this jump (moving from the sign opposite to s toward s)?
        if h != 0.0 and sh != s and (h_new > 0.0) != (h > 0.0):
            # time-to-zero: 0 = hs + (h - hs) e^{-kappa v*}
            v_star = -math.log(-hs / (h - hs)) / kappa
            v -= v_star
            h = 0.0
            continue
        return h_new
    return h


class BoucWen:
    """The Bouc-Wen constants; :meth:`advance` is the compiled :func:`bouc_wen_advance`."""

    __slots__ = ("alpha", "beta", "gamma")

    def __init__(self, alpha: float, beta: float, gamma: float = 0.0):
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.gamma = float(gamma)

    def advance(self, h: float, du: float) -> float:
        """Hysteresis voltage after the input changes by ``du`` volts (exact along the jump)."""
        return bouc_wen_advance(self.alpha, self.beta, self.gamma, float(h), float(du))
