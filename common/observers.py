"""External force observer (3.34)-(3.35): a disturbance observer on the DC motor.

(3.34) solves the motion equation (A.1.1) for the external torque on the device,
``tau_ext = J q'' + K_m q' - K_t i``, and (3.35) low-pass filters it. Differentiating encoder counts twice is
hopeless without the filter, and a first-order filter passes the quantisation spikes; this observer uses a
second-order, critically damped low-pass ``w^2/(s+w)^2`` (two cascaded exact first-order sections; THESIS-NOTES).

Discrete form: with the current held over each step, the centred second difference of the position satisfies
``J (q_k - 2 q_{k-1} + q_{k-2}) / dt^2 = K_t (i_{k-1} + i_{k-2}) / 2`` exactly for a pure inertia, so all terms
are evaluated at ``k-1``:

    raw_k = J (q_k - 2 q_{k-1} + q_{k-2})/dt^2 + K_m (q_k - q_{k-2})/(2 dt) - K_t (i_{k-1} + i_{k-2})/2

The observer returns the force **on the environment**, ``F_env = -tau_ext`` (the code base's convention).
"""

from __future__ import annotations

import dataclasses
import math

from common.params import ConfigError, Params, param


@dataclasses.dataclass(frozen=True)
class ObserverParams(Params):
    """Disturbance-observer external torque estimator (3.34)-(3.35)."""

    cutoff_rad_s: float = param(200.0, unit="rad/s", help="bandwidth w of the second-order low-pass (3.35)",
                                min=0.0, min_exclusive=True)
    inertia_kgm2: float | None = param(None, unit="kg·m²", help="nominal J (default: the plant's)")
    viscous_nms_per_rad: float | None = param(None, unit="N·m·s/rad", help="nominal K_m (default: the plant's)")
    torque_constant_nm_per_a: float | None = param(None, unit="N·m/A", help="nominal K_t (default: the plant's)")


class ObserverState:
    __slots__ = ("q1", "q2", "i1", "i2", "y1", "y2", "n")

    def __init__(self, q0: float = 0.0):
        self.q1 = q0
        self.q2 = q0
        self.i1 = 0.0
        self.i2 = 0.0
        self.y1 = 0.0
        self.y2 = 0.0
        self.n = 0


class ForceObserver:
    """``step(state, q_measured, i_applied_prev) -> F_env_hat``.

    ``i_applied_prev`` is the current that was applied over the step that just ended (``i_{k-1}``).
    """

    __slots__ = ("J", "Km", "Kt", "dt", "a", "inv_dt2", "inv_2dt")

    def __init__(self, p: ObserverParams, inertia_kgm2: float, viscous_nms_per_rad: float,
                 torque_constant_nm_per_a: float, dt_s: float):
        self.J = p.inertia_kgm2 if p.inertia_kgm2 is not None else inertia_kgm2
        self.Km = p.viscous_nms_per_rad if p.viscous_nms_per_rad is not None else viscous_nms_per_rad
        self.Kt = p.torque_constant_nm_per_a if p.torque_constant_nm_per_a is not None else torque_constant_nm_per_a
        if not (self.J > 0 and self.Kt > 0 and self.Km >= 0 and dt_s > 0):
            raise ConfigError("ForceObserver: J and K_t must be > 0, K_m >= 0, dt > 0")
        self.dt = dt_s
        self.a = math.exp(-p.cutoff_rad_s * dt_s)
        self.inv_dt2 = 1.0 / (dt_s * dt_s)
        self.inv_2dt = 0.5 / dt_s

    def step(self, st: ObserverState, q: float, i_prev: float) -> float:
        raw = (self.J * (q - 2.0 * st.q1 + st.q2) * self.inv_dt2 + self.Km * (q - st.q2) * self.inv_2dt
               - self.Kt * 0.5 * (i_prev + st.i1))
        if st.n < 2:  # the second difference needs two past samples
            raw = 0.0
            st.n += 1
        a = self.a
        y1 = a * st.y1 + (1.0 - a) * raw
        y2 = a * st.y2 + (1.0 - a) * y1
        if -1e-280 < y1 < 1e-280:
            y1 = 0.0
        if -1e-280 < y2 < 1e-280:
            y2 = 0.0
        st.q2, st.q1 = st.q1, q
        st.i2, st.i1 = st.i1, i_prev
        st.y1, st.y2 = y1, y2
        return -y2
