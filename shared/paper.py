"""The paper's numbers, in one place, in internal units (m, rad, min).

*Bilinear Modelling, Control and Stability of Directional Drilling* fixes its scenarios in
four tables; every default in bpicert — a job spec's nominal values, :class:`Batch`'s
``from_scalars``, ``SimOptions``, the actuator constants, the CLI flags, the LMI loop —
comes from here, so they cannot disagree. ``docs/reproduction.md`` says which of the
paper's results follow from these numbers and which do not.

>>> round(DELAY, 4)            # 14.997 ft at 200 ft/h, which the paper rounds to 4.5 min
4.4991
>>> round(GAINS_DEG["kpa"], 6)  # the degree reading of k_pa = 0.13 (docs/model.md §4)
7.448451
"""

from __future__ import annotations

import math
from types import MappingProxyType
from typing import Final

from bpicert.shared.units import DEG_PER_100FT, FT

__all__ = [
    "ROP",
    "KDLS",
    "DROP",
    "TURN",
    "SENSOR_OFFSET",
    "DELAY",
    "INC0",
    "AZI0",
    "STEP_INC",
    "STEP_AZI",
    "GAINS",
    "GAINS_DEG",
    "GAIN_SETS",
    "COMPENSATOR_TERMS",
    "HORIZON",
    "HFM_INC0",
    "HFM_AZI0",
    "T_A",
    "K_VI",
    "W_TF",
    "T_CYCLE",
    "K_P",
    "K_VP",
    "TABLE2_BUILD_RATE",
    "E1_ROP",
    "E1_KDLS",
    "E1_INC0",
    "E1_U",
    "E1_HORIZON",
    "INVARIANCE_INC0",
]

# -- Table 3: the LFM scenario ---------------------------------------------------------------
ROP: Final = 200.0 * FT / 60.0  #: m/min (200 ft/h)
KDLS: Final = 8.0 * DEG_PER_100FT  #: rad/m (8°/100 ft), curvature capability
DROP: Final = 1.0 * DEG_PER_100FT  #: rad/m (1°/100 ft), drop-rate magnitude α
TURN: Final = 0.5 * DEG_PER_100FT  #: rad/m (0.5°/100 ft), turn-rate bias V_tr
SENSOR_OFFSET: Final = 14.997 * FT  #: m, sensor-to-bit distance d_t
#: min: τ_d = d_t / V_rop = 4.4991 min, the paper's "4.5 min"; one value everywhere, so a job
#: that derives the delay from the sensor offset and a Batch built from these agree
DELAY: Final = SENSOR_OFFSET / ROP
INC0: Final = math.pi / 6  #: rad, initial inclination
AZI0: Final = math.pi / 6  #: rad, initial azimuth
STEP_INC: Final = 0.015  #: rad, inclination set-point step at t = 0
STEP_AZI: Final = 0.015  #: rad, azimuth set-point step at t = 0
#: the printed PI gains, acting on errors in rad (k_ii, k_ia in 1/min)
GAINS: Final = MappingProxyType({"kpi": 0.15, "kii": 0.01, "kpa": 0.13, "kia": 0.01})
#: the same numbers read as acting on errors in degrees: × 180/π per radian
GAINS_DEG: Final = MappingProxyType({k: v * 180.0 / math.pi for k, v in GAINS.items()})
#: the named gain sets of ``bpicert simulate --gains``
GAIN_SETS: Final = MappingProxyType({"paper-rad": GAINS, "paper-deg": GAINS_DEG})
COMPENSATOR_TERMS: Final = 3  #: N_c, the BPI's β⁴ truncation (eq. 21)
HORIZON: Final = 400.0  #: min, long enough for both figures

# -- Table 4: the HFM (drilling cycle and toolface actuator) ----------------------------------
HFM_INC0: Final = math.pi / 2  #: rad, the HFM scenario starts horizontal
HFM_AZI0: Final = math.pi / 2  #: rad
T_A: Final = 0.05 / 60.0  #: min (0.05 s), actuator lag
K_VI: Final = 6.0 * 60.0  #: 1/min (6 s⁻¹), velocity-loop integral gain
W_TF: Final = 2.0 * math.pi * 60.0  #: rad/min (2π rad/s), toolface rate limit ω̂_tf
T_CYCLE: Final = 10.0 / 60.0  #: min (10 s), drilling-cycle period
K_P: Final = 1.0 * 60.0  #: 1/min (1 s⁻¹), toolface position-loop gain
K_VP: Final = 0.5  #: velocity-loop proportional gain

# -- Table 2: the LMI loop -------------------------------------------------------------------
TABLE2_BUILD_RATE: Final = 4.6533e-3  #: rad/min, a = V_rop·K_dls as printed

# -- Table 1: experiment E1 ------------------------------------------------------------------
E1_ROP: Final = 100.0 * FT / 60.0  #: m/min (100 ft/h)
E1_KDLS: Final = 10.0 * DEG_PER_100FT  #: rad/m (10°/100 ft)
E1_INC0: Final = 2.5  #: rad (Table 1 calls it θ_azi; only the inclination enters)
E1_U: Final = 0.5  #: constant U_inc = U_azi
E1_HORIZON: Final = 100.0  #: min

#: the invariance study's initial inclinations (paper §5): π/18, π/9, π/6, π/3, π/2
INVARIANCE_INC0: Final = (math.pi / 18, math.pi / 9, math.pi / 6, math.pi / 3, math.pi / 2)
