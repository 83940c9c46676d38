"""Electrical view of the battery for BATTERY_STATUS: voltage, current, consumed charge.

The energy model (``energy/``) works in watts and percent of true capacity. Autopilots
report volts, amps and mAh, so the emulator adds a simple 12S LiPo pack: the open-circuit
voltage follows a typical LiPo cell curve of the SoC, the terminal voltage sags over an
internal resistance, and the current is the one that delivers the model's power
``P = V * I`` (``V = (Voc + sqrt(Voc^2 - 4 P R)) / 2``). Consumed charge integrates that
current, consumed energy is the model's ``consumed_wh`` exactly.
"""

from __future__ import annotations

import bisect
import math

__all__ = ["CELLS", "R_PACK_OHM", "cell_ocv_v", "pack_voltage_v"]

CELLS = 12
R_PACK_OHM = 0.04

_SOC = (0.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0)
_OCV = (3.27, 3.61, 3.69, 3.73, 3.77, 3.79, 3.82, 3.87, 3.93, 4.00, 4.08, 4.20)


def cell_ocv_v(soc_percent: float) -> float:
    """Open-circuit voltage of one LiPo cell at ``soc_percent`` (piecewise linear)."""
    s = min(max(soc_percent, 0.0), 100.0)
    i = min(bisect.bisect_right(_SOC, s), len(_SOC) - 1)
    s0, s1 = _SOC[i - 1], _SOC[i]
    v0, v1 = _OCV[i - 1], _OCV[i]
    return v0 + (v1 - v0) * (s - s0) / (s1 - s0)


def pack_voltage_v(soc_percent: float, power_w: float) -> float:
    """Terminal voltage (V) of the pack delivering ``power_w`` at ``soc_percent``."""
    voc = CELLS * cell_ocv_v(soc_percent)
    disc = voc * voc - 4.0 * power_w * R_PACK_OHM
    return 0.5 * (voc + math.sqrt(disc)) if disc > 0 else 0.5 * voc
