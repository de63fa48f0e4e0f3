"""One controller per channel: the three-axis attitude autopilot core (pure)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from autopilot.filters import NO_FILTERS, ChannelFilter, FilterConfig
from autopilot.fuzzy import FuzzyPDController, MembershipLayout
from autopilot.pd import PDController, PDGains

ChannelController = Callable[[float, float, float], float]
CONTROLLER_KINDS = ("pd", "fuzzy")


@dataclass(frozen=True)
class AutopilotConfig:
    """Same design, gains and table in every channel by default, as in the paper."""

    controller: str = "pd"
    pd_gains: PDGains = PDGains()
    fuzzy_layout: MembershipLayout = MembershipLayout()
    filters: FilterConfig = NO_FILTERS  # structural filters on the sensed angles (autopilot/filters.py)

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(f"controller must be one of {CONTROLLER_KINDS}, got {self.controller!r}")

    def make_channel(self) -> ChannelController:
        if self.controller == "pd":
            return PDController(self.pd_gains)
        return FuzzyPDController(self.fuzzy_layout)


class AttitudeAutopilot:
    """Maps (reference angles, measured angles, dt) to swing angles.

    Angle order follows the command order of the wire contract:
    (pitch theta, yaw psi, roll phi) -> (delta_theta, delta_psi, delta_phi).
    Each sensed angle passes its channel's structural filter first, designed at `rate_hz`
    (default: the config's design rate; FilterError if a section cannot be).
    """

    def __init__(self, config: AutopilotConfig = AutopilotConfig(), rate_hz: float | None = None) -> None:
        self.config = config
        self.pitch = config.make_channel()
        self.yaw = config.make_channel()
        self.roll = config.make_channel()
        self.rate_hz = config.filters.rate_hz if rate_hz is None else rate_hz
        sos = config.filters.design(self.rate_hz)
        self.filters = (ChannelFilter(sos[0]), ChannelFilter(sos[1]), ChannelFilter(sos[2]))

    def retune(self, config: AutopilotConfig) -> None:
        """The numbers of `config` (same controller, same filter sections) from the next sample on,
        every state kept: a ground station's PARAM_SET acting at a period boundary."""
        self.config = config
        for controller in (self.pitch, self.yaw, self.roll):
            if isinstance(controller, PDController):
                controller.retune(config.pd_gains)
            else:
                controller.retune(config.fuzzy_layout)  # type: ignore[attr-defined]
        for f, sos in zip(self.filters, config.filters.design(self.rate_hz), strict=True):
            f.retune(sos)

    def prime(self, reference_rad: tuple[float, float, float], angles_rad: tuple[float, float, float]) -> None:
        """Bumpless (re)start: take the current errors as the previous ones, the filters
        settled on the current angles."""
        for controller, f, ref, angle in zip((self.pitch, self.yaw, self.roll), self.filters, reference_rad,
                                             angles_rad):
            f.prime(angle)
            controller.prime(ref, angle)  # type: ignore[attr-defined]

    def __call__(self, reference_rad: tuple[float, float, float], angles_rad: tuple[float, float, float],
                 dt_s: float) -> tuple[float, float, float]:
        fp, fy, fr = self.filters
        return (
            self.pitch(reference_rad[0], fp(angles_rad[0]), dt_s),
            self.yaw(reference_rad[1], fy(angles_rad[1]), dt_s),
            self.roll(reference_rad[2], fr(angles_rad[2]), dt_s),
        )
