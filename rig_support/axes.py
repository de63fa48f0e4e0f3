"""The rig's named slots, written once: the vehicle's state, the channels and the body axes.

State (paper section II): (phi, psi, theta, w_x, w_y, w_z), the roll, yaw and pitch angles,
then the body rates about x (roll), y (yaw) and z (pitch).
Channels, and every per-channel tuple (commands delta_theta, delta_psi, delta_phi; gains,
references, counts): (pitch, yaw, roll).

So a channel's angle is the state's slot ANGLE_OF[channel] and its rate RATE_OF[channel], and
a body axis (x, y, z) turns the channel (roll, yaw, pitch). numba folds these module-level integers
and tuples into constants, so a kernel indexes by name at no cost.
"""

from __future__ import annotations

from rig_support.jit import kernel

# The state's slots.
PHI, PSI, THETA, W_X, W_Y, W_Z = 0, 1, 2, 3, 4, 5
# The channels' slots, and their names in that order.
PITCH, YAW, ROLL = 0, 1, 2
CHANNELS = ("pitch", "yaw", "roll")
# Each channel's angle and body rate in the state.
ANGLE_OF = (THETA, PSI, PHI)
RATE_OF = (W_Z, W_Y, W_X)
ANGLE_SLOT = dict(zip(CHANNELS, ANGLE_OF, strict=True))  # by the channel's name


@kernel
def channel_angles(x: tuple[float, ...]) -> tuple[float, float, float]:
    """(pitch theta, yaw psi, roll phi) of a state: what each channel's controller reads."""
    return (x[THETA], x[PSI], x[PHI])
