"""What the rig's sensors report about a plant state, for callers that hold a
:class:`~brakebench.emulator.plant.Plant` and a :class:`~brakebench.emulator.plant.PlantState`.

The sensor model is the kernel module :mod:`brakebench.emulator.kernels.sensors` (encoders,
force sensor, coil currents; run here interpreted); this module only reads a plant state into
it. Noise comes from a caller-owned ``random.Random`` so the plant step stays pure and a seed
reproduces a run bit for bit.
"""

from __future__ import annotations

import random

from brakebench.jit import interpreted

from .plant import Plant, PlantState, brake_angles

_k = interpreted("brakebench.emulator.kernels.sensors")


def brake_angles_rad(plant: Plant, state: PlantState) -> tuple[float, float, float, float]:
    return brake_angles(plant.design, *state.theta)


def encoder_counts(plant: Plant, state: PlantState) -> tuple[int, int, int, int]:
    """Absolute counts (unbounded ints; the register map wraps them to int32)."""
    cpr = plant.design.limits.encoder_counts_per_rev
    return tuple(round(x) for x in _k.turns(*brake_angles_rad(plant, state), cpr))  # type: ignore[return-value]


def encoder_angles_rad(plant: Plant, state: PlantState) -> tuple[float, float, float, float]:
    """Brake-shaft angles as the encoders see them (quantised unless the fidelity says not)."""
    if not plant.config.fidelity.encoder_quantisation:
        return brake_angles_rad(plant, state)
    cpr = plant.design.limits.encoder_counts_per_rev
    return tuple(_k.angle(c, cpr) for c in encoder_counts(plant, state))  # type: ignore[return-value]


def force_noise(cfg, rng: random.Random | None) -> tuple[float, float] | None:
    """The force sensor's noise for one reading [N] (x drawn first), or None when it has none
    (``cfg``: the plant's :class:`~brakebench.emulator.plant.PlantConfig`)."""
    if cfg.fidelity.sensor_noise and rng is not None and cfg.force_noise_n > 0:
        return rng.gauss(0.0, cfg.force_noise_n), rng.gauss(0.0, cfg.force_noise_n)
    return None


def force_reading(plant: Plant, state: PlantState, rng: random.Random | None
                  ) -> tuple[float, float]:
    """The force sensor's reading of the hand's force on the handle in ``state``."""
    cfg = plant.config
    noise = force_noise(cfg, rng)
    gx, gy = (0.0, 0.0) if noise is None else noise
    _, fx, fy = _k.force(state.hand_force_n[0], state.hand_force_n[1], cfg.force_bias_n[0],
                         cfg.force_bias_n[1], noise is not None, gx, gy,
                         cfg.force_resolution_n)
    return fx, fy


def brake_currents_a(plant: Plant, state: PlantState) -> tuple[float, float, float, float]:
    kt = plant.design.limits.brake_torque_constant_nm_per_a
    t = state.torque_nm
    return (_k.current(t[0], kt[0]), _k.current(t[1], kt[1]), _k.current(t[2], kt[2]),
            _k.current(t[3], kt[3]))
