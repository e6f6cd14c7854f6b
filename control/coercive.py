"""Controller 3, ``coercive`` — coercive force approximation (§7, Fig. 11; Swanson & Book's SDOF).

In contact, one brake alone displays the wall: brake i applied with the others released makes
the reference force R_i, and the handle can then only move along Q_i — the path on which shaft
i stands still, which is perpendicular to R_i. The rule chooses the R_i whose path leads *out*
of the wall, in the force domain (§7): with φ_d the counter-clockwise angle from the hand force
F_h to F_d and φ_R the same for a reference force,

* φ_d ≤ π (e.g. moving right in Fig. 11): the available R nearest F_d with φ_R > φ_d;
* φ_d > π (moving left, as in §8):          the available R nearest F_d with φ_R < φ_d.

Why it works: with brake i alone the hand drives the handle along Q_i in the direction q with
F_h·q > 0, i.e. q at φ_R − 90° for φ_R in (0, π) and at φ_R + 90° for φ_R in (π, 2π); the path
leaves the wall (q·F_d > 0) iff sin(φ_R − φ_d) > 0, resp. < 0. The paper states the test by
the half-plane of φ_d; we apply it by the half-plane of φ_R, which is the same whenever R and
F_d lie on the same side of F_h (the paper's figures) and stays right when the hand pushes
almost straight into the wall (φ_d ≈ π) and the nearest R is on the other side of F_h — found
on the §8 script, where the φ_d form picked a path leading *into* the wall.

"Available" is Eq. (1) as for the other controllers. The chosen brake gets the torque of F_d's
projection on R (saturated at its limit, which at §8's 1e7 N/m is the usual case). Only the
chosen brake is applied, as in the paper (§7): locking a second brake as well would leave the
2-DOF handle no path at all, so the others are released.

Out of contact, or with no usable hand-force direction, or when no reference force meets the
rule with γ < 90°, it falls back to :func:`brakebench.control.approximation.approximate`.

The formulas are the kernels of :mod:`brakebench.control.kernels.control`; this module adapts
them to :class:`~brakebench.control.passive.ControlParams` and ``Decision``.
"""

from __future__ import annotations

from brakebench import jit

from .approximation import available_forces
from .passive import ControlParams, Decision, control_decision

_ctl = jit.interpreted("brakebench.control.kernels.control")

#: τ of a choice (brake i, sign s, γ): ``coercive_torques(wx, wy, fdx, fdy, i, s, g)``, brake i
#: alone with the torque of F_d's projection on R_i (before saturation)
coercive_torques = _ctl.coercive_torques


def coercive_choice(wx, wy, signs, fd, fh, avail: list | None = None
                    ) -> tuple[int, int, float] | None:
    """(brake, sign, γ) chosen by the φ_R/φ_d rule, or None if no reference force qualifies."""
    i, s, g = _ctl.coercive_choice(fd[0], fd[1], fh[0], fh[1], available_forces(
        wx, wy, signs) if avail is None else avail)
    return None if i < 0 else (i, s, g)


def coercive_control(wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    """Controller 3: the coercive rule in contact, else the force approximation."""
    return control_decision(2, wx, wy, omega, fd, fh, v, p)
