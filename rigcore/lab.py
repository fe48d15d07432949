"""The lab's non-idealities in compiled form, for fast studies of what the real platform adds.

The emulators (drivers/nxt, drivers/qtm) put the paper's platform around the rig at the wire level,
in real time. The same effects, as far as they shape the closed loop, are applied here inside the
compiled simulator (:func:`rigcore.sim.simulate`), so a sweep over look-ahead and fault settings takes
seconds instead of hours; ``drivers/lab.py`` derives them from the emulators' configuration so both
run from one rig config, and the emulated runs check the fast ones.

Modelled, in the order a tick meets them:

* positions: the trailer pose pure pursuit sees is ``pose_latency_ms`` old and refreshed every
  ``pose_every`` ticks, with Gaussian noise (mocap latency, stream rate, relay over Bluetooth);
* angle sensors: Gaussian noise, then quantisation, on beta3 and beta2 (HiTechnic sensors);
* steering: a first-order servo lag, a slew limit, play in the linkage (backlash), the mechanical
  limit (:func:`steer_step`, also the NXT emulator's steering).

Not modelled here (only in the emulators): dropped frames, occlusions, lost telegrams, resets,
disconnects: events that the safety guards handle rather than the control law.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
from numba import njit

# effects layout for compiled code
(E_STEER_LAG_S, E_STEER_RATE_RAD_S, E_STEER_HALF_PLAY_RAD, E_SENSOR_QUANT_RAD, E_SENSOR_NOISE_RAD,
 E_POSE_DELAY_TICKS, E_POSE_EVERY, E_POSE_NOISE_M, E_HEADING_NOISE_RAD) = range(9)
E_SIZE = 9

# steering state layout: servo input after the lag, servo output after the slew limit, wheels
S_LAGGED, S_SERVO, S_WHEEL = range(3)
S_SIZE = 3


class LabEffects(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """What the compiled simulator adds to the ideal loop (defaults: nothing)."""

    steer_lag_ms: float = 0.0
    """Time constant of the steering servo's first-order response, 0 = none [ms]."""
    steer_rate_dps: float = 0.0
    """Slew limit of the steering servo, 0 = none [deg/s]."""
    steer_backlash_deg: float = 0.0
    """Total play of the steering linkage [deg]."""
    sensor_quant_deg: float = 0.0
    """Resolution of the angle sensors, 0 = exact [deg]."""
    sensor_noise_deg: float = 0.0
    """Standard deviation of angle-sensor noise, before quantisation [deg]."""
    pose_latency_ms: float = 0.0
    """Age of the trailer pose when pure pursuit uses it [ms], rounded to the nearest inner-loop tick
    (halves to even: 25 ms is 2 ticks at 100 Hz)."""
    pose_rate_hz: float = 0.0
    """Rate at which fresh poses arrive, 0 = every tick [Hz]."""
    pose_noise_m: float = 0.0
    """Standard deviation of position noise, per axis [m]."""
    heading_noise_deg: float = 0.0
    """Standard deviation of heading noise [deg]."""

    def __post_init__(self) -> None:
        for name in self.__struct_fields__:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")

    @property
    def ideal(self) -> bool:
        return all(getattr(self, n) == 0.0 for n in self.__struct_fields__)

    def array(self, lq_rate_hz: float) -> np.ndarray:
        """Pack for compiled code (layout ``E_*``), delays in ticks of the inner loop."""
        e = np.zeros(E_SIZE)
        e[E_STEER_LAG_S] = self.steer_lag_ms / 1000.0
        e[E_STEER_RATE_RAD_S] = math.radians(self.steer_rate_dps)
        e[E_STEER_HALF_PLAY_RAD] = math.radians(self.steer_backlash_deg) / 2.0
        e[E_SENSOR_QUANT_RAD] = math.radians(self.sensor_quant_deg)
        e[E_SENSOR_NOISE_RAD] = math.radians(self.sensor_noise_deg)
        e[E_POSE_DELAY_TICKS] = float(round(self.pose_latency_ms * lq_rate_hz / 1000.0))
        e[E_POSE_EVERY] = float(max(1, round(lq_rate_hz / self.pose_rate_hz))) if self.pose_rate_hz > 0 else 1.0
        e[E_POSE_NOISE_M] = self.pose_noise_m
        e[E_HEADING_NOISE_RAD] = math.radians(self.heading_noise_deg)
        return e


NO_EFFECTS = LabEffects().array(100.0)
"""The ideal loop: every effect off (any rate gives the same array)."""


@njit(cache=True)
def steer_step(st, target_rad, dt_s, lag_s, rate_rad_s, half_play_rad, limit_rad):
    """Move the steering towards ``target_rad`` for ``dt_s``; returns the wheel angle [rad].

    ``st`` (layout ``S_*``) is updated in place: the servo follows the target through a first-order
    lag (exact discretisation) and a slew limit; the wheels follow the servo only once the play of
    the linkage is taken up (half of it either side); the wheels stop at the mechanical limit. With
    every parameter 0 the wheels take the target at once, clipped to the limit.
    """
    if lag_s > 0.0:
        st[S_LAGGED] += (target_rad - st[S_LAGGED]) * (1.0 - math.exp(-dt_s / lag_s))
    else:
        st[S_LAGGED] = target_rad
    if rate_rad_s > 0.0:
        d = st[S_LAGGED] - st[S_SERVO]
        step = rate_rad_s * dt_s
        if d > step:
            d = step
        elif d < -step:
            d = -step
        st[S_SERVO] += d
    else:
        st[S_SERVO] = st[S_LAGGED]  # exactly the target: the ideal loop stays bit for bit the ideal loop
    servo = st[S_SERVO]
    wheel = st[S_WHEEL]
    if servo - wheel > half_play_rad:
        wheel = servo - half_play_rad
    elif wheel - servo > half_play_rad:
        wheel = servo + half_play_rad
    if wheel > limit_rad:
        wheel = limit_rad
    elif wheel < -limit_rad:
        wheel = -limit_rad
    st[S_WHEEL] = wheel
    return wheel


@njit(cache=True)
def quantise(x, quant_rad):
    """An angle sensor's resolution: ``x`` to the nearest multiple of ``quant_rad`` (0: exact)."""
    return quant_rad * round(x / quant_rad) if quant_rad > 0.0 else x


@njit(cache=True)
def sense_angle(true_rad, quant_rad, noise_rad):
    """An angle sensor: Gaussian noise (numba's generator, seeded by the caller), then :func:`quantise`
    (the brick emulator draws its noise from its own generator and quantises the same way)."""
    x = true_rad
    if noise_rad > 0.0:
        x += noise_rad * np.random.standard_normal()
    return quantise(x, quant_rad)
