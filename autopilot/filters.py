"""Structural filters: a cascade of discrete second-order sections per channel on the sensed
angle, before the control law (both controllers).

Each section is designed from its continuous prototype by the bilinear transform prewarped at
its own frequency (the notch's centre, the low-pass's corner, the lead/lag's geometric mean), so
the discrete section has the prototype's exact response there:

    notch     (s^2 + 2 zeta_z w0 s + w0^2) / (s^2 + 2 zeta_p w0 s + w0^2),
              zeta_p = width, zeta_z = width 10^(-depth_db / 20): depth_db down at w0, about
              2 width w0 wide at -3 dB of the depth
    low_pass  w^2 / (s^2 + 2 zeta w s + w^2)
    lead_lag  (s / w_zero + 1) / (s / w_pole + 1)   (phase lead when w_zero < w_pole)
    all_pass  (s^2 - 2 zeta w s + w^2) / (s^2 + 2 zeta w s + w^2): unit gain, -180 degrees at w,
              a phase-stabilising section (it turns a mode's phase, not its gain)
    raw       b0 + b1 z^-1 + b2 z^-2 over a0 + a1 z^-1 + a2 z^-2, as given (a stable a)

Only numpy: the autopilot deploys without scipy (the tests hold each section to scipy.signal).
A section's states start at rest and are reset with the controllers; a bumpless restart starts
them in the steady state of the angle they join at.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig_support.axes import CHANNELS
from rig_support.jit import kernel

FILTER_KINDS = ("notch", "low_pass", "lead_lag", "all_pass", "raw")
DEFAULT_DESIGN_RATE_HZ = 1000.0
IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0)  # (b0, b1, b2, a1, a2): passes its input exactly


class FilterError(ValueError):
    """A section that cannot be designed (one line naming its key)."""


@dataclass(frozen=True)
class FilterSection:
    kind: str
    frequency_rad_s: float = 0.0  # notch centre, low-pass corner
    depth_db: float = 0.0  # notch
    width: float = 0.0  # notch: the poles' damping ratio
    damping_ratio: float = 0.0  # low-pass
    zero_rad_s: float = 0.0  # lead/lag
    pole_rad_s: float = 0.0
    b: tuple[float, ...] = ()  # raw
    a: tuple[float, ...] = ()

    def prototype(self) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
        """(numerator, denominator) in s (s^2, s, 1 coefficients) and the prewarp frequency."""
        w = self.frequency_rad_s
        if self.kind == "notch":
            zp = self.width
            zz = zp * 10.0 ** (-self.depth_db / 20.0)
            return (1.0, 2.0 * zz * w, w * w), (1.0, 2.0 * zp * w, w * w), w
        if self.kind == "low_pass":
            return (0.0, 0.0, w * w), (1.0, 2.0 * self.damping_ratio * w, w * w), w
        if self.kind == "all_pass":
            z = self.damping_ratio
            return (1.0, -2.0 * z * w, w * w), (1.0, 2.0 * z * w, w * w), w
        if self.kind == "lead_lag":
            return (0.0, 1.0 / self.zero_rad_s, 1.0), (0.0, 1.0 / self.pole_rad_s, 1.0), math.sqrt(
                self.zero_rad_s * self.pole_rad_s)
        raise FilterError(f"{self.kind}: a raw section has no continuous prototype")

    def check(self, where: str) -> None:
        """FilterError naming `where` and the key if the section's numbers are unusable."""
        if self.kind not in FILTER_KINDS:
            raise FilterError(f"{where} kind: expected one of {', '.join(FILTER_KINDS)}, got {self.kind!r}")
        positive = {"notch": ("frequency_rad_s", "width"), "low_pass": ("frequency_rad_s", "damping_ratio"),
                    "all_pass": ("frequency_rad_s", "damping_ratio"),
                    "lead_lag": ("zero_rad_s", "pole_rad_s"), "raw": ()}[self.kind]
        for key in positive:
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0.0):
                raise FilterError(f"{where} {key}: must be a positive number, got {value!r}")
        if self.kind == "notch" and not (math.isfinite(self.depth_db) and self.depth_db >= 0.0):
            raise FilterError(f"{where} depth_db: must be a number >= 0, got {self.depth_db!r}")
        if self.kind == "raw":
            if len(self.b) != 3 or len(self.a) != 3 or not all(math.isfinite(v) for v in (*self.b, *self.a)):
                raise FilterError(f"{where} b, a: expected three finite numbers each (b0 b1 b2, a0 a1 a2)")
            if self.a[0] == 0.0:
                raise FilterError(f"{where} a: a0 must not be 0")
            if largest_pole(self.a) >= 1.0:
                raise FilterError(f"{where} a: the section's poles {np.roots(self.a)} are not inside the unit circle")

    def coefficients(self, rate_hz: float, where: str = "[filters]") -> tuple[float, float, float, float, float]:
        """(b0, b1, b2, a1, a2) at `rate_hz` (a0 = 1). FilterError if a frequency is not below
        Nyquist."""
        self.check(where)
        if self.kind == "raw":
            a0 = self.a[0]
            b0, b1, b2 = (v / a0 for v in self.b)
            return (b0, b1, b2, self.a[1] / a0, self.a[2] / a0)
        nyquist = math.pi * rate_hz
        for key in ("frequency_rad_s", "zero_rad_s", "pole_rad_s"):
            value = getattr(self, key)
            if value >= nyquist:
                raise FilterError(f"{where} {key}: {value:g} rad/s is not below Nyquist ({nyquist:.1f} rad/s at "
                                  f"{rate_hz:g} Hz)")
        num, den, w_warp = self.prototype()
        k = w_warp / math.tan(0.5 * w_warp / rate_hz)
        if num[0] == 0.0 and den[0] == 0.0:  # first order: s = K (1 - z^-1) / (1 + z^-1) once
            n = (num[1] * k + num[2], num[2] - num[1] * k, 0.0)
            d = (den[1] * k + den[2], den[2] - den[1] * k, 0.0)
        else:
            n = _bilinear2(num, k)
            d = _bilinear2(den, k)
        return (n[0] / d[0], n[1] / d[0], n[2] / d[0], d[1] / d[0], d[2] / d[0])


def largest_pole(a: tuple[float, ...]) -> float:
    """|z| of the larger root of a0 z^2 + a1 z + a2, in closed form: a pair on the unit circle is
    exactly 1 (np.roots' eigenvalues gave 0.9999999999999999 for [1, 0.5, 1]). The C build's too."""
    p, q = a[1] / a[0], a[2] / a[0]
    disc = p * p - 4.0 * q
    if disc < 0.0:
        return math.sqrt(q)
    return max(abs((-p + math.sqrt(disc)) / 2.0), abs((-p - math.sqrt(disc)) / 2.0))


def _bilinear2(p: tuple[float, float, float], k: float) -> tuple[float, float, float]:
    """p2 s^2 + p1 s + p0 with s = K (1 - z^-1) / (1 + z^-1), times (1 + z^-1)^2."""
    p2, p1, p0 = p[0] * k * k, p[1] * k, p[2]
    return (p2 + p1 + p0, 2.0 * (p0 - p2), p2 - p1 + p0)


@dataclass(frozen=True)
class FilterConfig:
    """Sections per channel (pitch, yaw, roll), designed at `rate_hz` unless the plant
    announces another rate."""

    pitch: tuple[FilterSection, ...] = ()
    yaw: tuple[FilterSection, ...] = ()
    roll: tuple[FilterSection, ...] = ()
    rate_hz: float = DEFAULT_DESIGN_RATE_HZ

    @property
    def active(self) -> bool:
        return bool(self.pitch or self.yaw or self.roll)

    def sections(self, channel: int) -> tuple[FilterSection, ...]:
        return (self.pitch, self.yaw, self.roll)[channel]

    def design(self, rate_hz: float | None = None) -> np.ndarray:
        """(3, sections, 5): each channel's sections (b0, b1, b2, a1, a2), padded with the
        identity so every channel has as many."""
        rate = self.rate_hz if rate_hz is None else rate_hz
        width = max(1, len(self.pitch), len(self.yaw), len(self.roll))
        out = np.tile(np.array(IDENTITY), (3, width, 1))
        for ci, name in enumerate(CHANNELS):
            for j, section in enumerate(self.sections(ci)):
                out[ci, j] = section.coefficients(rate, f"[[filters.{name}]] section {j + 1}:")
        return out


NO_FILTERS = FilterConfig()


@kernel
def cascade(sos: np.ndarray, state: np.ndarray, x: float) -> float:
    """One sample through the sections (transposed direct form II); `state` (sections, 2)
    moves in place."""
    for i in range(sos.shape[0]):
        y = sos[i, 0] * x + state[i, 0]
        state[i, 0] = sos[i, 1] * x - sos[i, 3] * y + state[i, 1]
        state[i, 1] = sos[i, 2] * x - sos[i, 4] * y
        x = y
    return x


@kernel
def settle(sos: np.ndarray, state: np.ndarray, x: float) -> None:
    """The states the sections hold in the steady state of a constant input x."""
    for i in range(sos.shape[0]):
        b0, b1, b2, a1, a2 = sos[i, 0], sos[i, 1], sos[i, 2], sos[i, 3], sos[i, 4]
        y = x * (b0 + b1 + b2) / (1.0 + a1 + a2)
        state[i, 0] = y - b0 * x
        state[i, 1] = b2 * x - a2 * y
        x = y


def response(sos: np.ndarray, w_rad_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """The cascade's frequency response at e^{i w T}."""
    zi = np.exp(-1j * np.asarray(w_rad_s) / rate_hz)
    h = np.ones(zi.shape, dtype=complex)
    for b0, b1, b2, a1, a2 in sos:
        h *= (b0 + b1 * zi + b2 * zi * zi) / (1.0 + a1 * zi + a2 * zi * zi)
    return h


class ChannelFilter:
    """One channel's cascade with its states (a small callable: angle in, filtered angle out)."""

    def __init__(self, sos: np.ndarray) -> None:
        self.sos = np.ascontiguousarray(sos, dtype=float)
        self.state = np.zeros((self.sos.shape[0], 2))
        self.passes = bool(np.all(self.sos == np.array(IDENTITY)))

    def reset(self) -> None:
        self.state[:] = 0.0

    def retune(self, sos: np.ndarray) -> None:
        """New coefficients from the next sample on, the states kept (as many sections as before)."""
        self.sos = np.ascontiguousarray(sos, dtype=float)
        self.passes = bool(np.all(self.sos == np.array(IDENTITY)))

    def prime(self, angle_rad: float) -> None:
        settle(self.sos, self.state, angle_rad)

    def __call__(self, angle_rad: float) -> float:
        return angle_rad if self.passes else float(cascade(self.sos, self.state, angle_rad))
