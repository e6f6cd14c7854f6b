"""Controller 2, ``approximation`` — force approximation in the passive FME (§3.1, Figs. 2, 4).

Eq. (1) leaves each brake one allowed torque sign s_i (from its velocity in slip, from the
hand torque in stick; see :mod:`brakebench.control.passive`), hence one available reference force
R_i = s_i W_i per brake (both ±W_i for a sticking brake nobody pushes). Their non-negative
combinations are the passive FME of this instant (§5.2: three adjacent regions when all four
brakes slip).

* F_d inside that cone: displayed exactly by the two available reference forces adjacent to
  it (F_d = α R̂_a + β R̂_b, α, β ≥ 0) — the "fully displayable region", γ = 0.
* F_d outside it: displayed by the nearest available reference force, with the magnitude of
  F_d's projection on it (the least-squares choice); γ is the angle between them (the paper's
  force approximation angle). At γ ≥ 90° nothing can be shown.
* F_d in the active region (F_d · v > 0 while the handle moves): nothing is displayed.

Torques are then scaled by one common factor into the brakes' limits.

The formulas are the kernels of :mod:`brakebench.control.kernels.control`; this module adapts
them to :class:`~brakebench.control.passive.ControlParams` and ``Decision``.
"""

from __future__ import annotations

from brakebench import jit

from .passive import ControlParams, Decision, control_decision

_ctl = jit.interpreted("brakebench.control.kernels.control")
_MODES = _ctl.MODES


def available_forces(wx, wy, signs, w_dir=None) -> list[tuple[float, int, int, float]]:
    """(angle, brake, sign, |W_i|) of each reference force Eq. (1) allows this cycle, sorted.

    ``w_dir`` — :func:`brakebench.control.passive.w_angles` of the same W, if already computed."""
    return _ctl.available_forces(wx, wy, signs, _ctl.w_angles(wx, wy) if w_dir is None else w_dir)


def approximate(wx, wy, signs, fdx: float, fdy: float,
                avail: list | None = None) -> tuple[list[float], str]:
    """Torques displaying F_d as well as the available reference forces allow (no limits),
    and the mode ("exact": inside their cone, "approx": by the nearest one).

    ``avail`` — :func:`available_forces` of the same W and signs, if already computed."""
    tau, mode = _ctl.approximate(fdx, fdy, available_forces(wx, wy, signs) if avail is None
                                 else avail)
    return list(tau), _MODES[mode]


def approximation_control(wx, wy, omega, fd, fh, v, p: ControlParams) -> Decision:
    """Controller 2: the force approximation (nothing displayed in the active region)."""
    return control_decision(1, wx, wy, omega, fd, fh, v, p)
