"""The one rate of datafarm: F = 15 Hz, DROID's control and recording rate.

DROID (Khazatsky et al., 2024) records its teleoperation episodes at 15 Hz and its robot
takes one action per 15 Hz period (`DROID_CONTROL_FREQUENCY = 15` in openpi's
`examples/droid/main.py`, the client `datafarm.sim.droid` follows). The paper resamples every
timed segment at F = 15 Hz before it reaches the encoder and the descriptors (appendix
"Trajectory inputs"), and finite differences are taken at spacing 1 / F. Every module that
needs the rate imports it from here, so the executor, the recorder, the features, the encoder,
the retimer and the report cannot disagree about it.
"""

from __future__ import annotations

F_HZ = 15.0  # Hz: DROID's control and recording rate, the rate of every learned model here

__all__ = ["F_HZ"]
