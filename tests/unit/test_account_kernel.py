"""The loop's per-cycle predicates and summary book-keeping (control/kernels/account.py), in both
engines: the loop runs them interpreted, the fused lockstep cycle compiled."""

from __future__ import annotations

import math

import numpy as np
import pytest

from brakebench import jit

_NAME = "brakebench.control.kernels.account"
ENGINES = ["python"] + (["compiled"] if jit.available() else [])

LIM = (2.0, 2.0, 1.5, 1.5)
Z4 = (0.0, 0.0, 0.0, 0.0)


@pytest.fixture(params=ENGINES)
def K(request):
    return jit.engine(_NAME, request.param)


@pytest.mark.parametrize("c, tau, ok", [
    ((0.0, 1.0, 1.5, 1.5), Z4, True),
    ((0.0, 2.0, 1.5, 1.6), Z4, False),  # past brake 4's limit
    ((-1e-9, 0.0, 0.0, 0.0), Z4, False),
    ((math.nan, 0.0, 0.0, 0.0), Z4, False),
    ((0.0, math.inf, 0.0, 0.0), Z4, False),
    ((0.5, 0.5, 0.5, 0.5), (0.0, 0.0, math.nan, 0.0), False),  # a torque not finite
    ((0.5, 0.5, 0.5, 0.5), (0.0, 0.0, 0.0, -math.inf), False),
])
def test_command_ok_refuses_what_cannot_be_sent(K, c, tau, ok):
    assert K.command_ok(c, LIM, tau) is ok


def test_current_predicates(K):
    m = (0.1, 2.4, 0.0, 1.9)
    c = (0.1, 0.0, 0.0, 0.0)
    assert K.current_disagrees(m, c, 0.25)
    assert not K.current_disagrees(m, m, 0.0)
    assert not K.current_disagrees((0.3, 0.0, 0.0, 0.0), Z4, 0.3)
    assert K.current_disagrees((0.0, 0.0, 0.0, math.nan), Z4, math.inf) is False
    assert K.current_over(m, LIM, 0.25, 1) == 0  # one cycle is not enough
    assert K.current_over(m, LIM, 0.25, 2) == 2  # the first brake above its limit
    assert K.current_over(m, LIM, 0.5, 5) == 0
    assert K.current_worst(m, c) == 1
    assert K.current_worst((1.0, 0.0, 1.0, 0.0), Z4) == 0  # a tie: the first
    assert K.force_over(3.0, 4.0, 24.0) and not K.force_over(3.0, 4.0, 25.0)


def _lists(K, compiled):
    if compiled:
        return np.zeros(K.N_N, dtype=np.int64), np.zeros(K.N_A), np.array([[0.0, 0.5]])
    return [0] * K.N_N, [0.0] * K.N_A, ((0.0, 0.5),)


def test_account_figures(K):
    compiled = K is not jit.interpreted(_NAME)
    N, A, M = _lists(K, compiled)
    wp, wn = (0.3, 0.0), (-1.0, 0.0)
    dt = 1e-3
    for i in range(100):  # at rest against the wall, pushed, brakes released: stuck, then a jam
        t = (i + 1) * dt
        K.account(N, A, M, t, dt, 4, 0.1 + i * 1e-3, True, 0b101, 1e-4, (0.0, 0.0),
                  (0.0, 5.0), Z4, (0.3, 0.01 * i), True, wp, wn, 1e-3, 0.1)
    assert N[K.N_CYCLES] == 100 and N[K.N_SEEN] == 0b101 and N[K.N_STOP_HITS] == 1
    assert A[K.A_MAX_GAMMA] == pytest.approx(0.199)
    assert A[K.A_STUCK] == pytest.approx(0.1) and A[K.A_JAMMED] == pytest.approx(0.1)
    assert A[K.A_DIST] == pytest.approx(0.99)  # along the wall (its tangent is y)
    # free and active modes do not count for γ; off the wall the distance stops
    K.account(N, A, M, 0.6, dt, 0, 1.0, False, 0, -1.0, (1.0, 0.0), (0.0, 0.0), Z4,
              (0.0, 0.0), True, wp, wn, 1e-3, 0.1)
    K.account(N, A, M, 0.601, dt, 3, math.nan, False, 0, -1.0, (1.0, 0.0), (0.0, 0.0), Z4,
              (0.0, 0.0), True, wp, wn, 1e-3, 0.1)
    assert A[K.A_MAX_GAMMA] == pytest.approx(0.199) and A[K.A_HAS_LAST] == 0.0
    assert A[K.A_JAM_RUN] == 0.0 and A[K.A_DIST] == pytest.approx(0.99)
    assert A[K.A_STUCK_MOVING] == pytest.approx(0.1)  # the script moved in [0, 0.5]
