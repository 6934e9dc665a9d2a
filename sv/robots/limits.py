"""The paper's Table I: joint limits common to Kuka, WAM, Baxter and Sawyer."""

from __future__ import annotations

import numpy as np

# Degrees, as printed in the paper (Table I), joints J0..J6: (min, max).
TABLE_I_DEG = np.array(
    [
        (-97.5, 97.5),
        (-114.6, 60.0),
        (-160.5, 160.5),
        (-2.865, 120.0),
        (-170.0, 74.5),
        (-90.0, 91.63),
        (-171.9, 171.9),
    ]
)
TABLE_I = np.deg2rad(TABLE_I_DEG)  # radians, shape (7, 2); code works in radians
