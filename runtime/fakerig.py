"""A stand-in rig for the bench process when no emulator is wanted (``rig="fake"``).

The handle rests at the emulator's default start pose with no hand force; nothing moves.
Enough to exercise the bench-process channel, the state machine and the logs without a
plant (the service's and the client's own tests).
"""

from __future__ import annotations

from brakebench.control.design import Design
from brakebench.control.kinematics import brake_angles, inverse_kinematics
from brakebench.device.fake import DEFAULT_FRAME

START_M = (0.28, 0.12)


def fake_frame_fn(design: Design):
    pose = inverse_kinematics(design, [START_M])
    tb = tuple(float(x) for x in brake_angles(pose.theta, design.k)[0])
    frame = DEFAULT_FRAME.__class__(theta_b_rad=tb, force_n=(0.0, 0.0), status=1, faults=0,
                                    counter=0, t_s=0.0)

    def fn(n, last_cmd):  # noqa: ARG001
        return frame

    return fn
