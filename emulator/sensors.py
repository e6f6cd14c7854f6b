"""What the rig's sensors report about a plant state.

* Encoders on the four brake shafts: theta_B = M Phi (Eqs. 10-11), absolute, quantised to
  ``Design.limits.encoder_counts_per_rev`` (count 0 = theta_B 0; rounding to the nearest count).
  Over Modbus the counts are always integers; ``fidelity.encoder_quantisation = false`` only
  gives plant-level users (the benchmark) the unquantised angles.
* Force sensor on the handle: the force of the hand on the handle, plus an optional bias,
  Gaussian noise (``fidelity.sensor_noise``) and quantisation (``PlantConfig``).
* Brake currents: the coil current behind the torque now (lag included), T_i / k_t,i.

Noise comes from a caller-owned ``random.Random`` so the plant step stays pure and a seed
reproduces a run bit for bit.
"""

from __future__ import annotations

import math
import random

from .plant import Plant, PlantState, brake_angles

TWO_PI = 2.0 * math.pi


def brake_angles_rad(plant: Plant, state: PlantState) -> tuple[float, float, float, float]:
    return brake_angles(plant.design, *state.theta)


def encoder_counts(plant: Plant, state: PlantState) -> tuple[int, int, int, int]:
    """Absolute counts (unbounded ints; the register map wraps them to int32)."""
    return counts_of(plant.design.limits.encoder_counts_per_rev,
                     *brake_angles_rad(plant, state))


def counts_of(cpr: int, b0: float, b1: float, b2: float, b3: float
              ) -> tuple[int, int, int, int]:
    """The counts of brake-shaft angles ``b0..b3`` [rad] at ``cpr`` counts per revolution."""
    return (round(b0 * cpr / TWO_PI), round(b1 * cpr / TWO_PI), round(b2 * cpr / TWO_PI),
            round(b3 * cpr / TWO_PI))


def encoder_angles_rad(plant: Plant, state: PlantState) -> tuple[float, float, float, float]:
    """Brake-shaft angles as the encoders see them (quantised unless the fidelity says not)."""
    if not plant.config.fidelity.encoder_quantisation:
        return brake_angles_rad(plant, state)
    cpr = plant.design.limits.encoder_counts_per_rev
    return tuple(c * TWO_PI / cpr for c in encoder_counts(plant, state))  # type: ignore[return-value]


def force_reading(
    plant: Plant, state: PlantState, rng: random.Random | None
) -> tuple[float, float]:
    return force_of(plant.config, state.hand_force_n[0], state.hand_force_n[1], rng)


def force_of(cfg, hand_fx_n: float, hand_fy_n: float, rng: random.Random | None
             ) -> tuple[float, float]:
    """The force sensor's reading of the hand's force on the handle (``cfg``: the plant's
    :class:`~brakebench.emulator.plant.PlantConfig`)."""
    return force_with(cfg, hand_fx_n, hand_fy_n, force_noise(cfg, rng))


def force_noise(cfg, rng: random.Random | None) -> tuple[float, float] | None:
    """The force sensor's noise for one reading [N] (x drawn first), or None when it has
    none."""
    if cfg.fidelity.sensor_noise and rng is not None and cfg.force_noise_n > 0:
        return rng.gauss(0.0, cfg.force_noise_n), rng.gauss(0.0, cfg.force_noise_n)
    return None


def force_with(cfg, hand_fx_n: float, hand_fy_n: float, noise: tuple[float, float] | None
               ) -> tuple[float, float]:
    """:func:`force_of` with its noise already drawn (:func:`force_noise`)."""
    fx = hand_fx_n + cfg.force_bias_n[0]
    fy = hand_fy_n + cfg.force_bias_n[1]
    if noise is not None:
        fx += noise[0]
        fy += noise[1]
    q = cfg.force_resolution_n
    if q > 0:
        fx, fy = round(fx / q) * q, round(fy / q) * q
    return fx, fy


def brake_currents_a(plant: Plant, state: PlantState) -> tuple[float, float, float, float]:
    kt = plant.design.limits.brake_torque_constant_nm_per_a
    return tuple(t / k if k > 0 else 0.0 for t, k in zip(state.torque_nm, kt, strict=True))  # type: ignore[return-value]
