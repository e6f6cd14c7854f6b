"""The scripted hand's target on one piece of its script, written once (a kernel module,
:mod:`brakebench.jit`).

:class:`brakebench.emulator.hand.HandTrajectory` evaluates it interpreted (``at``), the compiled
plant step from its piece table (:func:`brakebench.emulator.kernels.plant.advance`). A piece is
a row of :data:`N_PIECE` floats (``HandTrajectory`` builds them): t0, t1, kind, x0, y0, vx, vy,
cx, cy, r, phi0, w, press x, press y, side press (a circle's press toward its centre); kind
:data:`HOLD`, :data:`LINE` (``line`` and ``follow_wall``), :data:`CIRCLE`, or :data:`STILL`
(the target after the script: still, no press). ``follow_path`` pieces have no row.
"""

import math

from brakebench.jit import kernel

N_PIECE = 15
HOLD, LINE, CIRCLE, STILL = 0.0, 1.0, 2.0, 3.0


@kernel
def piece_target(row, tau):
    """(x, y, vx, vy, press x, press y) of the target ``tau`` s into the piece ``row``."""
    kind = row[2]
    if kind == LINE:
        vx, vy = row[5], row[6]
        return (row[3] + vx * tau, row[4] + vy * tau, vx, vy, row[12], row[13])
    if kind == CIRCLE:
        r, w = row[9], row[11]
        phi = row[10] + w * tau
        c, s = math.cos(phi), math.sin(phi)
        side = row[14]
        if side != 0.0:
            px, py = row[12] - side * c, row[13] - side * s
        else:
            px, py = row[12], row[13]
        return (row[7] + r * c, row[8] + r * s, -r * w * s, r * w * c, px, py)
    return (row[3], row[4], 0.0, 0.0, row[12], row[13])
