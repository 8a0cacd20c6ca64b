"""Tuned controller defaults for the PEA (Table A.2 plant), shared by the chapter-3 and chapter-4 experiments.

Owned by the chapter-3 PEA experiments (``experiments/ch3_pea.py``): change these only together with their
claims there. Tuned by simulation of :class:`common.plants.PEAPlant` at dt = 1e-4 s with the Bouc-Wen
hysteresis on, the strain gauge (0.1 nm noise) and the load cell (2 mN noise) of :mod:`common.sensors`;
checked over seeds 1-5 and with the plant off its nominal values (k, T_em +-10 %, m +20 %, c x2, a wider
hysteresis alpha = 0.5).

Why the numbers are so large (docs/thesis-interpretation.md): the laws invert the nominal ``B = [0; T_em/m]``, i.e. they treat
the stiffness-dominated PEA (poles near -1.19e4 and -7.3e5 rad/s, ``m/k = 1.155e-10 s^2``) as a double
integrator. Over one 1e-4 s step the slow pole reaches ``1 - e^{-1.19} = 0.70`` of its static response.

* SMPC (3.19), summed over steps: ``u = lam (m/T_em) [(C e + e_dot)/dt + D sum(C e + e_dot)]``. With the
  PEA's static gain ``T_em/k`` the integral part has a per-step loop gain ``g = lam (m/k) C D 0.70``; the
  proportional part ``lam (m/k) C / dt`` is small. The loop is stable up to about g = 2.4 (``(z-a)(z-1) +
  g z = 0`` with a = 0.30); for a sine of amplitude A and angular frequency w the RMS error of an integral
  loop is about ``A w dt / (sqrt(2) g)``, so 10 nm RMS on the 20 um, 1 Hz sine of Fig. 3.1 needs g >= 0.9.
  C D = 1.5e10 1/s^2 gives g = 1.2 (5.1 nm RMS); it diverged at C D = 3e10 on the hysteresis-free plant, so
  the gain margin is about 2.
* SMMRC (3.51): per step ``u_mr`` changes by ``-lam m/(D T_em) (Δsigma/dt + D sigma)`` with sigma = C e +
  e_dot, e = x_plant - x_model: per-step loop gain ``lam (m/k) C 0.70`` = 0.08 with C = 1e9 (settles a
  hysteresis jump in about 1.5 ms), proportional part ``lam (m/k) C / (D dt)`` = 0.012. Higher C settles
  faster (C = 3e9: 0.24 per step) but passes more strain-gauge noise into the true position: on the 0.5 nm
  step of Fig. 3.16 the largest deviation grew from about 15 % to 22 % of the step.
* SMFC (3.32): ``u`` changes per step by ``lam m/(b T_em) (Δsigma/dt + D sigma)``. In contact with a wall of
  stiffness K_e the force per volt is ``T_em K_e / (k + K_e)``, so the reference-step kick (proportional part)
  is ``lam m K_e / (b dt (k + K_e))`` (0.37 at 2e6 N/m, 0.71 at 5e6 N/m; it must stay below 1) and the integral
  per-step gain that times ``D dt``. b = 5, D = 1e4 works from 1e6 to 5e6 N/m (b = 2, D = 4000 diverged at 5e6).
"""

from __future__ import annotations

from common.smc import SlopeParams, SMFCParams, SMMRCParams, SMPCParams

#: SMPC (3.19) for PEA position tracking (fig3.1), used with the SMMRC below dictating the nominal plant.
PEA_SMPC = SMPCParams(c_per_s=1.5e5, slope=SlopeParams(kind="none", d0_per_s=1.0e5), lam=1.0,
                      deriv_cutoff_rad_s=3000.0)

#: SMMRC (3.51) making the hysteretic PEA follow its nominal linear model (A.2.11).
PEA_SMMRC = SMMRCParams(c_per_s=1.0e9, d_per_s=1.0e5, lam=1.0, deriv_cutoff_rad_s=3000.0,
                        use_contact_force=True, limit_v=60.0)

#: SMFC (3.32) for PEA force control against a stiff load cell, K_e 1e6-5e6 N/m (figs 3.2-3.4).
PEA_SMFC = SMFCParams(d_per_s=1.0e4, damping_estimate=5.0, lam=1.0, sigma_dot_cutoff_rad_s=0.0)

__all__ = ["PEA_SMPC", "PEA_SMMRC", "PEA_SMFC"]
