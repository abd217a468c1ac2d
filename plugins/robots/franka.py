"""Robot plugin ``franka``: Franka arms (FR3; a Panda/FER with a matching franky build) through franky.

One ``franky.Robot`` per arm. Every :meth:`FrankaRobot.command` re-issues, on each arm in turn within the
same call, an asynchronous ``CartesianVelocityWaypointMotion``: the twist, held for ``watchdog_periods``
times the loop's longest scheduled command gap (``dt_s``; with ``clock=frame`` its deadline, 2 ``dt_s``; the
robot's 1 kHz time), then a brake to rest. That is the watchdog: if the loop stops
sending, each arm brakes by itself once the hold has run out, at the deceleration the FR3's joints allow
(up to its Cartesian limit, not the smooth motions' share; :meth:`FrankaRobot.stop` brakes the same way
at once; docs/franka.md "Stopping").

Frames (R maps local to world; the rod's rest tangent is local z):

- W: dloctl's world frame. O_i: arm i's base frame, ``base_pose`` = W_T_O (position [m] and rotation).
- F: the flange; EE: the end-effector frame libfranka controls (``O_T_EE``; F_T_EE is read from the
  robot, i.e. whatever end effector is configured in Desk); K: the stiffness frame (``EE_T_K``).
- G: the rod end the arm holds, ``grasp_offset`` = F_T_G. The default is the Franka Hand's TCP
  (0.1034 m along the flange's z, -45 deg about it): the model assumes the rod end at the TCP with the
  rod's tangent along the gripper's local z. A gripper pose (:meth:`grippers`) is W_T_G = W_T_O O_T_EE
  inv(F_T_EE) F_T_G.
- Twists: libfranka's Cartesian velocity (what ``franky.Twist`` carries to the robot, no ``ee_frame``
  given) is the EE origin's linear velocity and the angular velocity, both expressed in O
  (libfranka ``CartesianVelocities``: "a frame parallel to the base frame whose origin is the
  end-effector frame"). The world twist (v_G, w) of the rod end is rotated into O and moved to the EE
  origin: v_EE = v_G + w x (p_EE - p_G) (rigid body); w is unchanged.

Wrenches (:meth:`wrenches`): libfranka's ``O_F_ext_hat_K`` is the external wrench estimated from the
joint torques at K, expressed in O. Its sign is configurable (``wrench_sign``): the default -1 takes it
as the wrench the robot exerts on its environment (libfranka issue #26: pulling the hand along +z_K
reads negative z), so the object's wrench on the gripper is -O_F_ext_hat_K. The moment is then moved
from K to the rod end G (m_G = m_K + (p_K - p_G) x f) and both are rotated into W. Check the sign on
the cell (docs/franka.md: hang a known mass): franky-sim reports zero external wrench, so no test
against it can.

Faults: a reflex (franky ``ControlException``), a network or command error on any arm stops every arm
at once (the object is held by both) and raises :class:`~dloctl.errors.HardwareError` naming the arm
and libfranka's error names; the plugin then refuses to move until :meth:`recover` (``dloctl recover``)
is called explicitly. It never recovers by itself.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from dloctl.contracts import PluginContext, Pose
from dloctl.errors import ConfigError, HardwareError
from dloctl.rod.so3 import exp_so3
from dloctl.validation import check_dataclass, spec

__all__ = ["FrankaRobot", "FrankaConfig", "ArmConfig", "End", "Realtime", "FR3_LIMITS", "pose_matrix", "world_to_ee_twist",
           "gripper_pose", "gripper_wrench"]

log = logging.getLogger(__name__)

# FR3 Cartesian limits: the lower of what franky 2.0.0 reports (Robot.*_limit.max: 1.7 m/s, 2.5 rad/s,
# 13 m/s^2, 25 rad/s^2, 6500 m/s^3, 12500 rad/s^3, Panda/FER values) and libfranka's FR3 constants
# (include/franka/rate_limiting.h: 3.0 m/s, 2.5 rad/s, 9 m/s^2, 17 rad/s^2, 4500 m/s^3, 8500 rad/s^3); docs/franka.md
LIMIT_KEYS = ("max_speed_m_s", "max_angular_speed_rad_s", "max_accel_m_s2", "max_angular_accel_rad_s2")
FR3_LIMITS = {"max_speed_m_s": 1.7, "max_angular_speed_rad_s": 2.5, "max_accel_m_s2": 9.0, "max_angular_accel_rad_s2": 17.0}
FR3_JERK = {"translation": 4500.0, "rotation": 8500.0}  # [m/s^3], [rad/s^3]
# FR3 joint limits (Franka's "Limits for Franka Research 3"; libfranka rate_limiting.h): position [rad],
# velocity caps [rad/s] (lowered near the range's ends, fr3_joint_speed_limits), acceleration, jerk
FR3_Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
FR3_DQ_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
FR3_DDQ_MAX = np.full(7, 10.0)
FR3_DDDQ_MAX = np.full(7, 5000.0)
_DQ_GAIN = np.array([12.0, 5.17, 7.0, 8.0, 34.0, 11.0, 34.0])  # libfranka computeUpper/LowerLimitsJointVelocity (FR3)
_DQ_OFFSET = np.array([0.30, 0.20, 0.20, 0.30, 0.35, 0.35, 0.35])
_DQ_UPPER_END = np.array([2.75010, 1.79180, 2.90650, -0.1458, 2.81010, 4.52050, 3.01960])
_DQ_LOWER_END = np.array([-2.750100, -1.791800, -2.906500, -3.048100, -2.810100, 0.54092, -3.019600])
# where _stopping_scale checks the speed limit along a ramp, as shares of its distance: both curves are
# smooth and monotone there, and tests/test_fr3_limits.py checks the result at 101 points
_RAMP_POINTS = np.linspace(0.0, 1.0, 9)[:, None]
RANGE_WARN_RAD = 0.05  # a joint this close to its position limit that slows the arm is reported (_warn_range_end)
_CURVE_ZERO = _DQ_OFFSET**2 / _DQ_GAIN  # [rad] the speed-limit curve is zero this close to its end
_Q_KEEP_OUT = 0.005  # [rad] a joint commanded towards the end of its range stops this far short of its position limit
_JACOBIAN_STEP_S = 0.01  # the Jacobian's rate along the motion is taken over one 10 ms loop period
_MIN_FACTOR = 1e-3  # franky's dynamics factors must be in (0, 1]
_ACCEL_NAMES = ("translation_acceleration_limit", "rotation_acceleration_limit")
_FR3_CEILING = {"translation_acceleration_limit": FR3_LIMITS["max_accel_m_s2"], "rotation_acceleration_limit": FR3_LIMITS["max_angular_accel_rad_s2"]}
BRAKE_HOLD_MS = 50  # the brake waypoint holds the zero twist this long (robot time) before the motion ends
HAND_TCP = [0.0, 0.0, 0.1034, 0.0, 0.0, -math.pi / 4]  # Franka Hand TCP in the flange frame (x y z rx ry rz)
HOST_PATTERN = r"[A-Za-z0-9][A-Za-z0-9.\-]{0,252}"
ROTATION_TOL = 1e-6  # |R^T R - I| and |det R - 1| for a configured matrix (a double-precision calibration)
# libfranka RobotState::control_command_success_rate is the share of the last 100 commands the robot
# received (1 kHz): 0.0 while no motion loop runs, and so 0.0 in a motion's first state, 1.0 only once the
# motion has run 100 ticks. It is judged only after that (robot time, 1 ms per state packet).
SUCCESS_WINDOW_TICKS = 100
_TICK_S = 0.001  # the FR3's control tick [s]
RATE_WARN_STEP = 0.05  # a success-rate warning again only when the rate has fallen this much below the last one's ...
RATE_RECOVERED = 0.02  # ... or after it rose this far above the warning level
MAX_WARNINGS = 20  # the newest warnings kept (status()["warnings"]; every one goes to the log)
SUCCESS_WINDOW_S = SUCCESS_WINDOW_TICKS * _TICK_S
_RECOVERY_RETRIES = 10  # recover(): attempts after the first while an arm is not idle yet ...
_RECOVERY_WAIT_S = 0.1  # ... this far apart [s]


class End(StrEnum):
    """Which end of the rod an arm holds."""

    s0 = "s0"
    sL = "sL"


class Realtime(StrEnum):
    """franky's RealtimeConfig: ``enforce`` refuses to connect without a real-time kernel."""

    enforce = "enforce"
    ignore = "ignore"


@dataclass
class ArmConfig:
    """One arm. Poses are [x, y, z, rx, ry, rz] (position [m], rotation vector [rad]) or [x, y, z,
    R11, R12, ..., R33] (a row-major rotation matrix, checked to be a proper rotation)."""

    host: str = spec("172.16.0.2", pattern=HOST_PATTERN, why="the arm's FCI address (IPv4 or host name)")
    holds: End = spec(End.s0)
    base_pose: list[float] = spec([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], ge=-10.0, le=10.0, min_length=6, max_length=12,
                                  why="W_T_O: x y z [m] + rotation vector [rad] or 9 matrix entries")
    grasp_offset: list[float] = spec(list(HAND_TCP), ge=-4.0, le=4.0, min_length=6, max_length=12,
                                     why="F_T_G, the rod end in the flange frame: x y z [m] + rotation")
    relative_dynamics_factor: float = spec(0.2, gt=0, le=1.0, why="the share of the Cartesian acceleration/jerk limits a motion ramps with "
                                           "(lowered further where the FR3's joint limits need it; braking uses the full share they allow)")
    torque_thresholds: list[float] = spec([20.0] * 7, gt=0, le=100.0, length=7, unit="N m", why="collision thresholds per joint")
    force_thresholds: list[float] = spec([30.0] * 6, gt=0, le=200.0, length=6, unit="N", why="Cartesian collision thresholds (x y z, moments)")
    # an ATI Net F/T sensor between flange and gripper (dloctl.netft, RDT over UDP): its wrench instead of O_F_ext_hat_K
    netft_host: str = spec("", pattern=rf"^$|^{HOST_PATTERN}$", why="the sensor's address; empty: the wrench is libfranka's O_F_ext_hat_K")
    netft_port: int = spec(49152, ge=1, le=65535, why="the sensor's RDT port")
    netft_counts_per_force: float = spec(1_000_000.0, gt=0, le=1e9, why="the sensor's calibration (Net F/T web page), counts per N")
    netft_counts_per_torque: float = spec(1_000_000.0, gt=0, le=1e9, why="counts per N m")
    sensor_pose: list[float] = spec([0.0] * 6, ge=-4.0, le=4.0, min_length=6, max_length=12,
                                    why="F_T_S, the sensor frame in the flange frame: x y z [m] + rotation")


def _two_arms() -> list[ArmConfig]:
    return [ArmConfig(host="172.16.0.2", holds=End.s0), ArmConfig(host="172.16.0.3", holds=End.sL, base_pose=[0.8, 0.0, 0.0, 0.0, 0.0, math.pi])]


@dataclass
class FrankaConfig:
    """The Franka cell. ``arms``: two for ``task=biarm`` (one holding s0, one sL), one holding sL for
    ``task=single_arm`` (s = 0 is clamped at ``task.base_pose``). Limits are set in the robots so they
    hold even if the loop dies; they may not exceed the FR3's (:data:`FR3_LIMITS`)."""

    arms: list[ArmConfig] = field(default_factory=_two_arms)
    realtime: Realtime = spec(Realtime.enforce)
    watchdog_periods: float = spec(1.2, ge=1.0, le=50.0,
                                   why="motion duration in the loop's command gaps (dt_s; with clock=frame its deadline, 2 dt_s): "
                                       "the arm holds its last twist this long after the last command, then brakes")
    max_speed_m_s: float = spec(0.10, gt=0, le=FR3_LIMITS["max_speed_m_s"], unit="m/s", why="rod end speed limit set in the robot")
    max_angular_speed_rad_s: float = spec(0.6, gt=0, le=FR3_LIMITS["max_angular_speed_rad_s"], unit="rad/s")
    max_accel_m_s2: float = spec(1.0, gt=0, le=FR3_LIMITS["max_accel_m_s2"], unit="m/s^2")
    max_angular_accel_rad_s2: float = spec(6.0, gt=0, le=FR3_LIMITS["max_angular_accel_rad_s2"], unit="rad/s^2")
    success_rate_warn: float = spec(0.95, ge=0, le=1.0, why="warn when an arm's control_command_success_rate falls below")
    success_rate_stop: float = spec(0.80, ge=0, le=1.0, why="stop both arms when it falls below (<= success_rate_warn)")
    wrench_sign: float = spec(-1.0, ge=-1.0, le=1.0, why="-1: O_F_ext_hat_K is the robot's wrench on the object; +1: the object's on the robot")
    stop_timeout_s: float = spec(1.0, gt=0, le=10.0, unit="s", why="how long stop() waits for the arms to brake before the robot's own stop")
    joint_limit_margin: float = spec(0.8, gt=0, le=0.9, why="the share of the FR3's joint velocity/acceleration/jerk limits a command may need "
                                     "(the rest covers the Jacobian's change over a ramp and the robot's own inverse kinematics)")
    # a `dloctl calibrate` OUT.yaml: each arm's base_pose is taken from it (matched by host; the file wins
    # over arms[i].base_pose), and an arm the file does not name, or names with another `holds`, is refused
    calibration_file: str = ""


# ---------------------------------------------------------------------------------------------- frame math (pure)
def pose_matrix(values: list[float] | np.ndarray, key: str) -> np.ndarray:
    """4x4 homogeneous transform from [x y z rx ry rz] or [x y z R11 .. R33]; ConfigError naming ``key``
    if the rotation is not proper (orthonormal, det +1)."""
    v = np.asarray(values, dtype=float)
    T = np.eye(4)
    T[:3, 3] = v[:3]
    if v.shape == (6,):
        T[:3, :3] = exp_so3(v[3:])
    elif v.shape == (12,):
        R = v[3:].reshape(3, 3)
        if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOL or abs(np.linalg.det(R) - 1.0) > ROTATION_TOL:
            raise ConfigError(f"{key}: the 3x3 matrix is not a proper rotation (R^T R = I and det R = +1 within {ROTATION_TOL:g}), got {v[3:].tolist()}")
        T[:3, :3] = R
    else:
        raise ConfigError(f"{key} must be [x, y, z, rx, ry, rz] or [x, y, z, R11, ..., R33], got {len(v)} numbers")
    return T


def _calibrated_bases(path: str, arms: list[ArmConfig], bases: dict[int, list[float]]) -> dict[str, Any]:
    """Put each arm's calibrated base pose (``dloctl calibrate``'s file) into ``bases``; returns the
    document. ConfigError (one line, naming the file and the arm) if an arm is missing or holds another end."""
    from dloctl.calibration import read_calibration

    doc = read_calibration(path)
    if not isinstance(doc.get("arms"), list):
        raise ConfigError(f"robot.params.calibration_file {path!r}: 'arms' must be a list of calibrated arms, got {doc.get('arms')!r}")
    found = {str(a.get("host")): a for a in doc["arms"] if isinstance(a, dict)}
    for i, a in enumerate(arms):
        entry = found.get(a.host)
        if entry is None:
            raise ConfigError(f"robot.params.calibration_file {path!r} has no arm {a.host!r} (it has {sorted(found) or 'none'}); "
                              "calibrate this cell or fix robot.params.arms")
        if str(entry.get("holds")) != End(a.holds).value:
            raise ConfigError(f"robot.params.calibration_file {path!r}: arm {a.host} was calibrated holding {entry.get('holds')}, "
                              f"robot.params.arms says {End(a.holds).value}")
        pose = entry.get("base_pose")
        if (not isinstance(pose, list) or len(pose) not in (6, 12)
                or not all(isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 10.0 for v in pose)):
            raise ConfigError(f"robot.params.calibration_file {path!r}: arm {a.host}'s base_pose must be 6 or 12 finite numbers "
                              f"within ±10 ([x, y, z, rx, ry, rz] or [x, y, z, R11..R33]), got {pose!r}")
        bases[i] = [float(v) for v in pose]
    return doc


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def gripper_pose(W_T_O: np.ndarray, O_T_EE: np.ndarray, F_T_EE: np.ndarray, F_T_G: np.ndarray) -> np.ndarray:
    """W_T_G, the held rod end in the world: W_T_O O_T_EE inv(F_T_EE) F_T_G."""
    return W_T_O @ O_T_EE @ _inv(F_T_EE) @ F_T_G


def world_to_ee_twist(twist_w: np.ndarray, R_WO: np.ndarray, p_ee_o: np.ndarray, p_g_o: np.ndarray) -> np.ndarray:
    """The rod end's world twist (v_G, w) [m/s, rad/s] as libfranka's EE twist in O: v_EE = v_G + w x
    (p_EE - p_G), rotated into O (positions in O [m])."""
    v_o = R_WO.T @ twist_w[:3]
    w_o = R_WO.T @ twist_w[3:]
    return np.concatenate([v_o + np.cross(w_o, p_ee_o - p_g_o), w_o])


def gripper_wrench(f_ext_o: np.ndarray, sign: float, R_WO: np.ndarray, p_k_o: np.ndarray, p_g_o: np.ndarray) -> np.ndarray:
    """The object's wrench on the gripper at G in W from libfranka's O_F_ext_hat_K (force [N], moment
    [N m] at K, in O): f = sign f_ext, m_G = sign m_K + (p_K - p_G) x f, rotated into W."""
    f = sign * np.asarray(f_ext_o[:3], dtype=float)
    m = sign * np.asarray(f_ext_o[3:], dtype=float) + np.cross(p_k_o - p_g_o, f)
    return np.concatenate([R_WO @ f, R_WO @ m])


def fr3_joint_speed_limits(q: np.ndarray) -> np.ndarray:
    """The FR3's joint speed limits [rad/s] at joint positions q (7,): its velocity caps, lowered towards
    each end of a joint's range (libfranka computeUpper/LowerLimitsJointVelocity; the lower of the two
    directions, so the bound holds whichever way the joint turns)."""
    return np.minimum(FR3_DQ_MAX, _curve_speed(_curve_room(np.asarray(q, dtype=float))))


def limiting_joints(q: np.ndarray, q_commanded: np.ndarray) -> np.ndarray:
    """Per joint, of the measured position ``q`` and the commanded one (libfranka ``RobotState.q_d``, the
    trajectory the FCI judges its limits on), the one nearer the end of its speed-limit curve: an arm
    held back by a load lags its commanded trajectory, whose limits are then the tighter ones. A
    non-finite commanded position counts as the measured one."""
    q = np.asarray(q, dtype=float)
    qc = np.asarray(q_commanded, dtype=float)
    qc = np.where(np.isfinite(qc), qc, q)
    return np.where(_curve_room(qc) < _curve_room(q), qc, q)


def _curve_room(q: np.ndarray) -> np.ndarray:
    """Each joint's distance [rad] to the nearer end of its speed-limit curve (the gain and offset are the
    same both ways, so the lower of the two limits is the curve at the nearer end)."""
    return np.minimum(_DQ_UPPER_END - q, q - _DQ_LOWER_END)


def _curve_speed(room: np.ndarray, gain: np.ndarray = _DQ_GAIN, offset: np.ndarray = _DQ_OFFSET) -> np.ndarray:
    """libfranka's speed-limit curve at distance ``room`` from its end: max(0, -c + sqrt(k room)) [rad/s]."""
    return np.maximum(0.0, -offset + np.sqrt(np.maximum(0.0, gain * room)))


def fr3_joint_speed_bounds(q: np.ndarray, horizon_s: float, margin: float) -> np.ndarray:
    """The largest joint speeds v [rad/s] (7,) that stay within ``margin`` of the FR3's speed limits
    (:func:`fr3_joint_speed_limits`) for ``horizon_s`` at that speed: a joint held at v for the horizon
    comes v x horizon closer to the end of its range, where its limit is lower. Per joint, towards its
    nearer end at distance d (the lower of the two limits, as there): v <= margin (-c + sqrt(g (d - v T))),
    with w = v / margin + c, w^2 + g T margin w - g (d + T margin c) <= 0, whose root bounds w; capped at
    margin x the velocity cap. Horizon 0: margin x the limit at q."""
    d = _curve_room(np.asarray(q, dtype=float))
    b = _DQ_GAIN * float(horizon_s) * margin
    disc = b * b + 4.0 * _DQ_GAIN * (d + float(horizon_s) * margin * _DQ_OFFSET)
    w = 0.5 * (-b + np.sqrt(np.maximum(disc, 0.0)))
    return np.minimum(margin * FR3_DQ_MAX, np.maximum(0.0, margin * (w - _DQ_OFFSET)))


def _stopping_scale(dq: np.ndarray, ee_twist: np.ndarray, q: np.ndarray, accel: np.ndarray, horizon_s: float,
                    margin: float, upper: float = 1.0) -> float:
    """The largest scale s <= ``upper`` of ``ee_twist`` (joint speeds v = s ``dq``) with which every joint,
    held for ``horizon_s`` (T) and then ramped to rest with its twist (each component at ``accel``,
    franky's per-component ramp: the slowest component sets the time, τ s at scale s, so joint i
    decelerates at dq_i / τ whatever s), (a) stays within ``margin`` of its speed limit all along the
    ramp, as the limit falls towards the end of its range, and (b) stops within half its distance to its
    position limit, or to the point where its speed limit reaches zero if that comes first, less
    _Q_KEEP_OUT. So a joint driven towards the end of its range slows down and stops
    short of it. Bisection on s (the conditions only tighten as s grows); inf when nothing moves."""
    moving = dq > 0
    if not moving.any():
        return math.inf
    nz = ee_twist != 0.0
    with np.errstate(divide="ignore"):  # a moving component with no acceleration: τ = inf, no motion at all
        tau = float(np.max(np.abs(ee_twist[nz]) / accel[nz])) if nz.any() else 0.0
    room = _curve_room(q)
    d_curve = room[moving]
    # the room to stop in: to the position limit or to where the speed limit's curve reaches zero, whichever
    # comes first (joints 4 and 6: 5-8 mrad inside the position limits), less the keep-out
    d_pos = np.maximum(np.minimum(np.minimum(FR3_Q_MAX - q, q - FR3_Q_MIN), room - _CURVE_ZERO) - _Q_KEEP_OUT, 0.0)[moving]
    dq, gain, offset = dq[moving], _DQ_GAIN[moving], _DQ_OFFSET[moving]
    frac = _RAMP_POINTS
    T = float(horizon_s)

    def ok(scale: float) -> bool:
        v = scale * dq
        ramp = 0.5 * v * scale * tau  # the ramp's distance: v^2 / (2 a), a = dq / τ
        total = v * T + ramp
        if np.any(total > 0.5 * d_pos):
            return False
        # the limit only falls along the ramp: the full speed within it at the ramp's end is enough
        # (1e-12 rad/s: a rounding slack, so that a speed exactly at the bound passes)
        if np.all(v <= margin * _curve_speed(d_curve - total, gain, offset) + 1e-12):
            return True
        x = v * T + frac * ramp  # where the joint is along the ramp ...
        speed = v * np.sqrt(1.0 - frac)  # ... and how fast it still moves there
        return bool(np.all(speed <= margin * _curve_speed(d_curve - x, gain, offset) + 1e-12))

    if ok(upper):
        return upper
    lo, hi = 0.0, upper
    for _ in range(16):  # to 2^-16 of the scale
        mid = 0.5 * (lo + hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _joint_maps(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two inverse kinematics of the EE twist (6,) -> joint velocities (7,): the minimum-norm one (the
    pseudo-inverse, what franky-sim resolves) and the one that holds the elbow (joint 3) still (the FR3's
    Cartesian interface keeps the elbow unless it is commanded). Near a singularity of the elbow-held
    6x6 block its map is infinite (no safe speed)."""
    P = np.linalg.pinv(J)
    cols = [0, 1, 3, 4, 5, 6]
    Q = np.full((7, 6), np.inf)
    block = J[:, cols]
    if np.linalg.cond(block) < 1e8:
        Q = np.zeros((7, 6))
        Q[cols] = np.linalg.inv(block)
    return P, Q


def joint_safe_dynamics(J: np.ndarray, J_ahead: np.ndarray, ee_twist: np.ndarray, q: np.ndarray, accel: np.ndarray,
                        jerk: np.ndarray, margin: float, horizon_s: float = 0.0, ramp: float = 0.0) -> tuple[float, float, float]:
    """(speed scale, acceleration factor, jerk factor) that keep the joint motion an EE twist implies within
    ``margin`` of the FR3's joint limits. J (6, 7): the zero Jacobian of the EE at q; J_ahead: at the
    joints one _JACOBIAN_STEP_S along the motion; ``ee_twist`` (6,) in O; ``accel``/``jerk`` (6,): the
    per-component Cartesian limits franky's ramp uses at factor 1 (x y z, rotations); ``horizon_s``: how
    long the arm may hold the scaled twist (the watchdog's hold), over which each joint's speed must stay
    within its limit as the joint nears the end of its range (:func:`fr3_joint_speed_bounds`); ``ramp`` > 0:
    the acceleration factor (of ``accel``) the motion ramps at, at most — the twist is then also slow
    enough that the arm, holding it for the horizon and then ramping it to rest at that rate, keeps each
    joint within its speed limit all along and stops it within half its distance to the end of its range
    (:func:`_stopping_scale`; a command the arm cannot slow down fast
    enough along the limit's curve ends in a velocity reflex just before the range's end: measured on
    the emulated FR3, joint 7 at 0.131 rad/s against its 0.1296 limit, decelerating at 1.3 rad/s²).

    joint velocity = G v (G: both inverse kinematics, elementwise the larger); joint acceleration <= G a_max
    + |dG/dt v| (the Cartesian ramp is per component, franky/ruckig); joint jerk <= G j_max + 2 |dG/dt| a.
    Factors are clipped to [_MIN_FACTOR, 1]."""
    P, Q = _joint_maps(J)
    G = np.maximum(np.abs(P), np.abs(Q))
    dq = np.maximum(np.abs(P @ ee_twist), np.abs(Q @ ee_twist))
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = float(np.nanmin(np.where(dq > 0, fr3_joint_speed_bounds(q, horizon_s, margin) / dq, np.inf), initial=np.inf))
        if ramp > 0.0 and speed > 0.0:
            speed = _stopping_scale(dq, ee_twist, q, accel * ramp, horizon_s, margin, min(speed, 1.0))
    scale = min(1.0, speed)
    v = ee_twist * scale
    dG = (np.linalg.pinv(J_ahead) - P) / _JACOBIAN_STEP_S  # the map's rate along the motion
    coupling = np.abs(dG @ v)
    with np.errstate(divide="ignore", invalid="ignore"):
        f_acc = float(np.min((margin * FR3_DDQ_MAX - coupling) / (G @ accel)))
        f_acc = min(1.0, max(_MIN_FACTOR, f_acc if math.isfinite(f_acc) else _MIN_FACTOR))
        f_jerk = float(np.min((margin * FR3_DDDQ_MAX - 2.0 * np.abs(dG) @ (f_acc * accel)) / (G @ jerk)))
        f_jerk = min(1.0, max(_MIN_FACTOR, f_jerk if math.isfinite(f_jerk) else _MIN_FACTOR))
    return scale, f_acc, f_jerk


def brake_headroom(wanted: dict[str, float], ceiling: dict[str, float]) -> float:
    """The factor k >= 1 by which both configured Cartesian acceleration limits (``wanted``, franky's limit
    names [m/s^2], [rad/s^2]) can be raised together within ``ceiling`` (the FR3's and the robot's): the
    robot's limits are set to k x wanted, a smooth motion ramps at 1/k of them (the configured limits),
    a brake at up to all of them."""
    return max(1.0, min(ceiling[n] / wanted[n] for n in _ACCEL_NAMES))


def brake_dynamics(J: np.ndarray, J_ahead: np.ndarray, ee_twist: np.ndarray, previous: np.ndarray, q: np.ndarray,
                   accel: np.ndarray, jerk: np.ndarray, margin: float) -> tuple[float, float]:
    """(acceleration factor, jerk factor) for braking from EE twist ``ee_twist`` (O, [m/s, rad/s]) to rest
    within ``margin`` of the FR3's joint limits (:func:`joint_safe_dynamics`'s bounds). Only the twist's
    components that move — in this twist or in ``previous``, the one the arm may still be ramping from —
    decelerate: franky plans each Cartesian component on its own (ruckig), and a component at rest with a
    zero target stays at rest, so the others' limits add nothing to the joints' acceleration."""
    moving = (np.abs(ee_twist) > 0.0) | (np.abs(previous) > 0.0)
    if not moving.any():
        return 1.0, 1.0
    _, f_acc, f_jerk = joint_safe_dynamics(J, J_ahead, ee_twist, q, accel * moving, jerk * moving, margin)
    return f_acc, f_jerk


def shortest_motion_ms(accel: np.ndarray, jerk: np.ndarray, f_acc: float, f_jerk: float) -> int:
    """The minimum duration [ms, robot time] of a motion's twist waypoint, so that franky never re-plans it
    from its final braking phase (docs/franka.md "Planner errors": ruckig 0.17.3 cannot plan from a state on
    that parabola, and franky re-plans a motion from its own state after its first 1 ms tick).

    franky plans the twist with ruckig in second order: each component's Cartesian acceleration is ramped at
    the jerk limit ``f_jerk`` x ``jerk`` [m/s^3, rad/s^3] and bounded by ``f_acc`` x ``accel`` [m/s^2,
    rad/s^2] (per component, x y z then rotations), so the final braking phase lasts at most
    f_acc accel / (f_jerk jerk). A waypoint lasting at least the re-plan tick (1 ms), that phase and one more
    tick has not begun it at the re-plan. Longer motions are unchanged; short ones (small corrections) take
    a few ms instead of one or two, with lower accelerations and jerks."""
    with np.errstate(divide="ignore", invalid="ignore"):
        brake_s = np.where((accel > 0.0) & (jerk > 0.0), (f_acc * accel) / (f_jerk * jerk), 0.0)
    # (- 1e-9 ms: a duration that is a whole number of milliseconds up to rounding stays that number)
    return int(math.ceil((2.0 * _TICK_S + float(np.max(brake_s, initial=0.0))) * 1000.0 - 1e-9))


def planner_safe_jerk(go: float, brake: float) -> float:
    """The twist waypoint's jerk factor ``go`` kept 1 ppm below the brake's (``brake``) when they are equal:
    at the switch to the brake franky re-plans from the twist's trajectory state, which for a zero twist
    still braking lies on its final braking parabola, the one ruckig 0.17.3 cannot plan from when the
    brake's jerk limit is the same (docs/franka.md "Planner errors"). Never raises a factor."""
    return brake * (1.0 - 1e-6) if abs(go - brake) <= 1e-6 * brake else go


def _new_motion(rate_before: float, t_before_s: float, rate: float, t_s: float) -> bool:
    """True if the success rate fell faster than it can within one motion: by more than one command
    (0.01) per 1 ms tick of robot time since the last read. Then a new motion started in between (its
    window restarts at 0.0) although the plugin saw no state without one: a move issued while the last
    motion was ending (franky ``is_in_control`` still true) starts a new one when that motion ends first."""
    if not (math.isfinite(rate_before) and math.isfinite(t_before_s) and math.isfinite(t_s)):
        return False
    return rate_before - rate > 1e-9 + (1.0 / SUCCESS_WINDOW_TICKS) * max(0.0, t_s - t_before_s) / _TICK_S


def _matrix(affine: Any) -> np.ndarray:
    return np.asarray(affine.matrix, dtype=float)


def error_names(errors: Any) -> list[str]:
    """The set flags of a ``franky.Errors`` (libfranka's error names)."""
    return sorted(n for n in dir(errors) if not n.startswith("_") and isinstance(getattr(errors, n, None), bool) and getattr(errors, n))


def _names_in(message: str) -> list[str]:
    return re.findall(r'"([a-z_]+)"', message)


# franky's "Motion planner failed with error code N": N is ruckig's Result (ruckig/result.hpp), the
# online trajectory generator franky plans every waypoint motion with
PLANNER_ERRORS = {
    -1: "unclassified error",
    -100: "invalid input (ruckig ErrorInvalidInput)",
    -101: "trajectory duration beyond the numerical limits (ruckig ErrorTrajectoryDuration)",
    -110: "no time-optimal profile found for a component, step 1 (ruckig ErrorExecutionTimeCalculation)",
    -111: "the components' profiles could not be synchronised, step 2 (ruckig ErrorSynchronizationCalculation)",
}


# -110 as met on the twin (docs/franka.md "Planner errors"): ruckig 0.17.3's second-order step 1 (franky plans
# Cartesian velocity motions with an infinite jerk) finds no profile from a state on its own final braking
# parabola, and franky re-plans from its trajectory's own state within a motion (e.g. on the motion's second
# tick when the robot reported a nonzero elbow velocity or acceleration at its start)
PLANNER_KNOWN_CAUSE = {-110: "franky re-planned from its own trajectory's state on the final braking parabola, which ruckig 0.17.3 "
                             "cannot plan from (a client-side defect, not a robot limit: docs/franka.md, Planner errors)"}


def planner_detail(text: str, state: Any, dynamics: tuple[float, float, float], twist: np.ndarray) -> str:
    """For franky's planner failure ``text`` ("Motion planner failed with error code N"): what N means
    (:data:`PLANNER_ERRORS`, :data:`PLANNER_KNOWN_CAUSE`), the commanded EE velocity and acceleration the
    robot reported at the plugin's last read (``state`` O_dP_EE_c [m/s, rad/s], O_ddP_EE_c [m/s^2, rad/s^2],
    base frame O) and the last command's (speed scale, acceleration, jerk factor) and EE ``twist`` (O).
    franky's planner runs in its control thread: the failure ends that thread's motion and surfaces at the
    next ``move()``, so the state was read after the failed motion had ended (an FR3 reports zero commanded
    motion then), not the planner's start. "" for other text."""
    m = re.search(r"Motion planner failed with error code (-?\d+)", text)
    if m is None:
        return ""
    code = int(m.group(1))
    parts = [f"planner error {code}: {PLANNER_ERRORS.get(code, 'unknown code')}"]
    if code in PLANNER_KNOWN_CAUSE:
        parts.append(PLANNER_KNOWN_CAUSE[code])
    with contextlib.suppress(Exception):  # a state cut by the fault: the meaning alone
        v = np.r_[np.asarray(state.O_dP_EE_c.linear, dtype=float), np.asarray(state.O_dP_EE_c.angular, dtype=float)]
        a = np.r_[np.asarray(state.O_ddP_EE_c.linear, dtype=float), np.asarray(state.O_ddP_EE_c.angular, dtype=float)]
        parts.append(f"robot's commanded velocity {np.round(v, 6).tolist()}, acceleration {np.round(a, 6).tolist()} "
                     "(read after the failed motion ended)")
    parts.append(f"last command: twist {np.round(np.asarray(twist, dtype=float), 6).tolist()}, "
                 f"scale/acceleration/jerk factors {[round(float(x), 6) for x in dynamics]}")
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------------- the plugin
@dataclass
class _Arm:
    """A connected arm: its config, franky Robot and the transforms fixed at open()."""

    index: int
    cfg: ArmConfig
    W_T_O: np.ndarray
    F_T_G: np.ndarray
    robot: Any = None
    EE_T_G: np.ndarray = field(default_factory=lambda: np.eye(4))
    EE_T_K: np.ndarray = field(default_factory=lambda: np.eye(4))
    O_T_EE: np.ndarray = field(default_factory=lambda: np.eye(4))
    f_ext: np.ndarray = field(default_factory=lambda: np.zeros(6))
    netft: Any = None  # a dloctl.netft.NetFTClient when the arm has a Net F/T sensor
    EE_T_S: np.ndarray = field(default_factory=lambda: np.eye(4))  # the sensor frame in the EE frame
    success_rate: float = 1.0
    time_s: float = math.nan  # the robot's own clock (1 ms per state packet)
    motion_since_s: float = math.nan  # robot time of the first state read in the current motion (NaN: none runs)
    state: Any = None  # the last franky.RobotState read
    accel: np.ndarray = field(default_factory=lambda: np.zeros(6))  # the Cartesian limits set in the robot, per component
    jerk: np.ndarray = field(default_factory=lambda: np.zeros(6))
    dynamics: tuple[float, float, float] = (1.0, 1.0, 1.0)  # the last command's (speed scale, acceleration, jerk factor)
    smooth: float = 1.0  # the relative acceleration factor that gives the configured limits back (1/k, _configure)
    brake: tuple[float, float] = (1.0, 1.0)  # the last command's brake (acceleration, jerk factor), for stop()
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))  # the last EE twist sent (O) [m/s, rad/s]
    warned_rate: float = math.nan  # the highest rate since this arm's last success-rate warning (NaN: none since it recovered)
    warned_joint: int = -1  # the joint whose range end last slowed this arm, warned once per approach (-1: none)


class FrankaRobot:
    """The Franka arms of the cell (see the module docstring). Built without I/O; :meth:`open` imports
    franky and connects."""

    Config = FrankaConfig

    def __init__(self, config: FrankaConfig, context: PluginContext) -> None:
        self.config = config
        self.dt_s = float(context.dt_s)
        arms = list(config.arms)
        for i, a in enumerate(arms):
            if not isinstance(a, ArmConfig):
                raise ConfigError(f"robot.params.arms[{i}] must be a mapping of ArmConfig keys, got {a!r}")
            check_dataclass(a, f"robot.params.arms[{i}]")
        holds = [End(a.holds) for a in arms]
        if context.arms == 2 and sorted(h.value for h in holds) != ["s0", "sL"]:
            raise ConfigError(f"robot.params.arms: task with 2 arms needs two arms, one with holds=s0 and one with holds=sL; got {[h.value for h in holds]}")
        if context.arms == 1 and holds != [End.sL]:
            raise ConfigError("robot.params.arms: task with 1 arm (s = 0 clamped at task.base_pose) needs exactly one arm with holds=sL; "
                              f"got {[h.value for h in holds]}")
        if len({a.host for a in arms}) != len(arms):
            raise ConfigError(f"robot.params.arms: each arm needs its own host, got {[a.host for a in arms]}")
        if config.success_rate_stop > config.success_rate_warn:
            raise ConfigError(f"robot.params.success_rate_stop ({config.success_rate_stop}) must be <= success_rate_warn ({config.success_rate_warn})")
        if config.wrench_sign not in (-1.0, 1.0):
            raise ConfigError(f"robot.params.wrench_sign must be -1 or 1, got {config.wrench_sign!r}")
        bases = {i: list(a.base_pose) for i, a in enumerate(arms)}
        self.calibration: dict[str, Any] | None = None
        if config.calibration_file:
            self.calibration = _calibrated_bases(config.calibration_file, arms, bases)
        order = sorted(range(len(arms)), key=lambda i: holds[i].value)  # grippers() lists s0 first
        self._arms = []
        for i in order:
            a = arms[i]
            T_go = pose_matrix(a.grasp_offset, f"robot.params.arms[{i}].grasp_offset")
            if np.linalg.norm(T_go[:3, 3]) > 0.5:
                raise ConfigError(f"robot.params.arms[{i}].grasp_offset: the rod end is {np.linalg.norm(T_go[:3, 3]):.3f} m from the flange; at most 0.5 m")
            where = f"robot.params.calibration_file arm {a.host}" if self.calibration is not None else f"robot.params.arms[{i}].base_pose"
            self._arms.append(_Arm(i, a, pose_matrix(bases[i], where), T_go))
        self.base_pose = context.base_pose  # the clamp (single arm), world frame; informational here
        # the limits set in the robots: the plugin's own, or the supervisor's where those are lower (a
        # plugin may only tighten a limit, never loosen one)
        self.limits = {k: float(getattr(config, k)) for k in LIMIT_KEYS}
        if context.safety is not None:
            for k in LIMIT_KEYS:
                self.limits[k] = min(self.limits[k], float(getattr(context.safety, k)))
        # the hold, in the loop's longest scheduled command gap (dt_s; the frame clock's deadline, 2 dt_s)
        gap_s = context.command_gap_s if context.command_gap_s is not None else self.dt_s
        # (- 1e-9 ms: a hold that is a whole number of milliseconds up to rounding stays that number)
        self.duration_ms = max(1, int(math.ceil(config.watchdog_periods * gap_s * 1000.0 - 1e-9)))
        self._franky: Any = None
        self._fault: str | None = None
        self._stopped = False
        self._moving = False
        self._lock = threading.Lock()  # stop() may come from another thread (signal clean-up, TUI)
        self.warnings: list[str] = []
        self.command_times_s: np.ndarray = np.full(len(self._arms), math.nan)  # monotonic time each arm's last command went out

    # ------------------------------------------------------------------ lifecycle
    @property
    def watchdog_s(self) -> float:
        """How long an arm keeps its last commanded twist without a new command [s of robot time]."""
        return self.duration_ms / 1000.0

    @property
    def fault(self) -> str | None:
        """The fault that stopped the arms (None: none); cleared only by :meth:`recover`."""
        return self._fault

    def open(self) -> None:
        """Import franky, connect every arm and set its limits and collision thresholds, then read its
        state. Raises HardwareError (franky missing, unreachable host, version mismatch, another client,
        no real-time kernel with realtime=enforce, limits above the robot's), one line naming the arm."""
        try:
            import franky
        except ImportError:
            raise HardwareError("robot franka needs franky: pip install 'dloctl[franka]' (franky-control; see docs/franka.md for Panda/FER)") from None
        self._franky = franky
        rt = franky.RealtimeConfig.Enforce if Realtime(self.config.realtime) is Realtime.enforce else franky.RealtimeConfig.Ignore
        try:
            for arm in self._arms:
                arm.robot = self._connect(franky, arm, rt)
                self._configure(arm)
                self._read(arm)
                arm.EE_T_G = _inv(_matrix(arm.robot.state.F_T_EE)) @ arm.F_T_G
                arm.EE_T_K = _matrix(arm.robot.state.EE_T_K)
                if arm.cfg.netft_host:
                    arm.netft = self._open_netft(arm)
        except BaseException:
            self.close()
            raise

    def _open_netft(self, arm: _Arm) -> Any:
        """Start the arm's Net F/T stream and wait for its first record. Raises HardwareError naming the arm."""
        from dloctl.netft import NetFTClient

        c = arm.cfg
        client = NetFTClient(c.netft_host, c.netft_port, c.netft_counts_per_force, c.netft_counts_per_torque)
        try:
            client.open()
            client.read()
        except HardwareError as err:
            client.close()
            raise HardwareError(f"{self._where(arm)}: {err}") from None
        arm.EE_T_S = _inv(_matrix(arm.robot.state.F_T_EE)) @ pose_matrix(c.sensor_pose, f"robot.params.arms[{arm.index}].sensor_pose")
        return client

    def _where(self, arm: _Arm) -> str:
        return f"robot franka: arm {arm.index} ({arm.cfg.host}, holds {End(arm.cfg.holds).value})"

    def _connect(self, franky: Any, arm: _Arm, rt: Any) -> Any:
        where = self._where(arm)
        try:
            return franky.Robot(arm.cfg.host, realtime_config=rt)
        except franky.IncompatibleVersionException as err:
            raise HardwareError(f"{where}: robot server version does not match this franky's libfranka ({err}); install a franky built against "
                                "the libfranka your robot's system version needs (docs/franka.md)") from None
        except franky.RealtimeException as err:
            raise HardwareError(f"{where}: no real-time kernel ({err}); run on a PREEMPT_RT kernel, or set robot.params.realtime=ignore "
                                "(more communication_constraints_violation reflexes)") from None
        except franky.NetworkException as err:
            raise HardwareError(f"{where}: cannot connect ({' '.join(str(err).split())}); check the address, the cable, that FCI is "
                                "activated in Desk and that no other client is connected") from None
        except franky.Exception as err:
            raise HardwareError(f"{where}: {type(err).__name__}: {' '.join(str(err).split())}") from None

    def _configure(self, arm: _Arm) -> None:
        r, where = arm.robot, self._where(arm)
        lever = float(np.linalg.norm(arm.F_T_G[:3, 3] - _matrix(r.state.F_T_EE)[:3, 3]))
        # the robot limits the EE, the supervisor the rod end: the EE's speed is at most v + w |lever|
        lim = self.limits
        wanted = {"translation_velocity_limit": lim["max_speed_m_s"] + lim["max_angular_speed_rad_s"] * lever,
                  "rotation_velocity_limit": lim["max_angular_speed_rad_s"],
                  "translation_acceleration_limit": lim["max_accel_m_s2"] + lim["max_angular_accel_rad_s2"] * lever,
                  "rotation_acceleration_limit": lim["max_angular_accel_rad_s2"]}
        try:
            for name, value in wanted.items():
                limit = getattr(r, name)
                if value > min(limit.max, _FR3_CEILING.get(name, math.inf)):
                    raise HardwareError(f"{where}: {name} {value:g} is above the robot's {min(limit.max, _FR3_CEILING.get(name, math.inf)):g}; "
                                        "lower robot.params limits")
            # the acceleration limits set in the robot are the brake's: the configured ones raised by one factor
            # k (both, so one relative factor 1/k gives every other motion exactly the configured limits back),
            # as far as the FR3 and the robot allow (docs/franka.md "Stopping")
            k = brake_headroom(wanted, {n: min(getattr(r, n).max, _FR3_CEILING[n]) for n in _ACCEL_NAMES})
            arm.smooth = 1.0 / k
            for name, value in wanted.items():
                getattr(r, name).set(value * k if name in _ACCEL_NAMES else value)
            # Cartesian jerk: the FR3's (franky reports the Panda's, higher); the joint-limit factors scale it down per motion
            for name, value in (("translation_jerk_limit", FR3_JERK["translation"]), ("rotation_jerk_limit", FR3_JERK["rotation"])):
                limit = getattr(r, name)
                limit.set(min(float(limit.max), self.config.joint_limit_margin * value))
            arm.accel = np.array([r.translation_acceleration_limit.get()] * 3 + [r.rotation_acceleration_limit.get()] * 3, dtype=float)
            arm.jerk = np.array([r.translation_jerk_limit.get()] * 3 + [r.rotation_jerk_limit.get()] * 3, dtype=float)
            r.relative_dynamics_factor = 1.0  # each motion carries its own factors (command())
            r.set_collision_behavior(list(arm.cfg.torque_thresholds), list(arm.cfg.force_thresholds))
        except self._franky.Exception as err:
            raise HardwareError(f"{where}: could not set limits or collision behaviour: {' '.join(str(err).split())}") from None

    def _read(self, arm: _Arm) -> None:
        """Refresh the arm's cached state (pose, external wrench, success rate, robot time); a reflex
        the robot reports, or a success rate below ``success_rate_stop`` in a motion that has run for the
        robot's whole measurement window (:data:`SUCCESS_WINDOW_S` of robot time since the first state of
        the motion this plugin read), is a fault. Raises HardwareError."""
        s = arm.robot.state
        arm.state = s
        arm.O_T_EE = _matrix(s.O_T_EE)
        arm.f_ext = np.asarray(s.O_F_ext_hat_K, dtype=float)
        rate_before, t_before = arm.success_rate, arm.time_s
        arm.success_rate = float(s.control_command_success_rate)
        arm.time_s = float(s.time.to_sec())
        mode = str(s.robot_mode)
        # the motion's age by the robot's clock (the wall clock only if a state carried no time)
        now = arm.time_s if math.isfinite(arm.time_s) else time.monotonic()
        if not mode.endswith("Move"):
            arm.motion_since_s = math.nan
        elif math.isnan(arm.motion_since_s) or _new_motion(rate_before, t_before, arm.success_rate, arm.time_s):
            arm.motion_since_s = now
            arm.warned_rate = math.nan  # a new motion's window: its own first warning
        if self._fault is not None:
            return
        if mode.endswith("Reflex") or mode.endswith("UserStopped"):
            names = error_names(s.current_errors) or error_names(s.last_motion_errors)
            kind = "reflex" if mode.endswith("Reflex") else "user stop (the enabling device or an emergency stop)"
            self._halt(f"{self._where(arm)}: {kind}: {', '.join(names) or mode}; both arms stopped; check the cell, then `dloctl recover`")
        window_full = mode.endswith("Move") and now - arm.motion_since_s >= SUCCESS_WINDOW_S
        if self._moving and window_full and arm.success_rate < self.config.success_rate_warn:
            if arm.success_rate < self.config.success_rate_stop:
                self._halt(f"{self._where(arm)}: control_command_success_rate {arm.success_rate:.3f} below {self.config.success_rate_stop} "
                           "(network or real-time trouble); both arms stopped")
            # one line when the rate falls below the warning level, another each time it falls
            # RATE_WARN_STEP below the highest rate since the last line; none again until it has recovered
            # by RATE_RECOVERED (a line per cycle filled the log and the trace, and blocked the loop on a
            # pipe nobody read)
            if math.isnan(arm.warned_rate) or arm.success_rate <= arm.warned_rate - RATE_WARN_STEP:
                arm.warned_rate = arm.success_rate
                msg = f"{self._where(arm)}: control_command_success_rate {arm.success_rate:.3f} below {self.config.success_rate_warn}"
                self.warnings.append(msg)
                del self.warnings[:-MAX_WARNINGS]
                log.warning(msg)
        elif window_full and arm.success_rate >= min(1.0, self.config.success_rate_warn + RATE_RECOVERED):
            arm.warned_rate = math.nan
        if window_full and not math.isnan(arm.warned_rate):
            arm.warned_rate = max(arm.warned_rate, arm.success_rate)  # the high-water mark a new fall is measured from

    def raw_state(self, i: int) -> Any:
        """Arm i's (in :meth:`grippers` order) current ``franky.RobotState``, for diagnostics and tests."""
        return self._arms[i].robot.state

    def close(self) -> None:
        """Stop and release the arms (idempotent, never raises)."""
        with contextlib.suppress(Exception):  # close never raises
            self.stop()
        for arm in self._arms:
            arm.robot = None
            if arm.netft is not None:
                arm.netft.close()
                arm.netft = None

    # ------------------------------------------------------------------ state
    def grippers(self) -> list[Pose]:
        """Rod-end poses W_T_G, world frame, [s0, sL] (reads each arm's state, ~0.1 ms). Raises
        HardwareError when it finds a fault (a reflex, a lost connection), once; after that it returns
        the last poses it could read (the loop's clean-up may still ask) while :meth:`command` refuses."""
        faulted = self._fault is not None
        out = []
        for arm in self._arms:
            if arm.robot is None:
                raise HardwareError(f"{self._where(arm)}: not connected (open() first)")
            try:
                self._read(arm)
            except HardwareError:
                raise
            except Exception as err:  # noqa: BLE001  # any SDK error reading the state is a hardware fault
                if not faulted:
                    self._fail(arm, err)
            T = arm.W_T_O @ arm.O_T_EE @ arm.EE_T_G
            out.append(Pose(T[:3, 3].copy(), T[:3, :3].copy()))
        return out

    def wrenches(self) -> np.ndarray | None:
        """(n_arms, 6) force [N] and moment [N m] the object exerts on each gripper at its rod end,
        world frame, from the last state read (see the module docstring for the sign)."""
        rows = []
        for arm in self._arms:
            p_g = (arm.O_T_EE @ arm.EE_T_G)[:3, 3]
            if arm.netft is not None:
                # the sensor reports the wrench on its tool side (gripper + object) in its own frame S:
                # rotate into O and carry the moment from S's origin to the rod end, then into W
                O_T_S = arm.O_T_EE @ arm.EE_T_S
                w = np.asarray(arm.netft.read().wrench, dtype=float)
                f_o, m_o = O_T_S[:3, :3] @ w[:3], O_T_S[:3, :3] @ w[3:]
                rows.append(gripper_wrench(np.concatenate([f_o, m_o]), 1.0, arm.W_T_O[:3, :3], O_T_S[:3, 3], p_g))
                continue
            p_k = (arm.O_T_EE @ arm.EE_T_K)[:3, 3]
            rows.append(gripper_wrench(arm.f_ext, self.config.wrench_sign, arm.W_T_O[:3, :3], p_k, p_g))
        return np.array(rows)

    def status(self) -> dict[str, Any]:
        """What the trace/TUI may record: each arm's control_command_success_rate, robot time [s],
        the fault (or None), the newest warnings (up to MAX_WARNINGS), the skew between the arms' last
        commands (the second arm's move went out this long after the first's) [ms] (NaN: one arm), and
        ``range_end``: the arms a joint near the end of its range slows now ("arm I joint J"; the loop
        names them when a trial stalls)."""
        t = self.command_times_s
        skew = float(np.ptp(t)) * 1e3 if len(t) > 1 and np.all(np.isfinite(t)) else math.nan
        range_end = [f"{self._where(a)}: joint {a.warned_joint + 1} at the end of its range" for a in self._arms if a.warned_joint >= 0]
        return {"success_rate": [a.success_rate for a in self._arms], "robot_time_s": [a.time_s for a in self._arms],
                "fault": self._fault, "warnings": list(self.warnings), "command_skew_ms": skew, "range_end": range_end}

    # ------------------------------------------------------------------ motion
    def _check(self, arm: _Arm) -> None:
        if self._fault is not None:
            raise HardwareError(self._fault)
        if arm.robot is None:
            raise HardwareError(f"{self._where(arm)}: not connected (open() first)")

    def command(self, twists: np.ndarray, dt_s: float) -> None:
        """Re-issue each arm's velocity motion: (n_arms, 6) rod-end twists (v [m/s], w [rad/s]), world
        frame, held for the watchdog duration. Non-blocking (franky queues the motion for its control
        thread). Raises HardwareError on a fault on any arm, after stopping every arm."""
        tw = np.asarray(twists, dtype=float).reshape(len(self._arms), 6)
        if not np.all(np.isfinite(tw)):
            self._halt(f"robot franka: non-finite twist command {tw.tolist()}; both arms stopped")
        if self._fault is not None:
            raise HardwareError(self._fault)
        if self._stopped:
            return
        motions = []
        for arm, t in zip(self._arms, tw, strict=True):
            self._check(arm)
            p_ee = arm.O_T_EE[:3, 3]
            p_g = (arm.O_T_EE @ arm.EE_T_G)[:3, 3]
            ee = world_to_ee_twist(t, arm.W_T_O[:3, :3], p_ee, p_g)
            motions.append(self._motion(arm, ee))
        self._moving = True
        self.command_times_s[:] = math.nan  # this cycle's moves only (the skew is NaN unless every arm's went out)
        for arm, motion in zip(self._arms, motions, strict=True):  # built first: the moves go out back to back
            try:
                if not arm.robot.is_in_control:  # this move starts a new motion loop: its success rate starts at 0 again
                    arm.motion_since_s = math.nan
                arm.robot.move(motion, asynchronous=True)
            except Exception as err:  # noqa: BLE001  # franky raises its own types and plain RuntimeError ("Net Exception")
                self._fail(arm, err)
            self.command_times_s[self._arms.index(arm)] = time.perf_counter()

    def _dynamics(self, arm: _Arm, ee: np.ndarray) -> tuple[float, float, float]:
        """(speed scale, acceleration factor, jerk factor) within the FR3's joint limits for EE twist ``ee``
        at the arm's last state (:func:`joint_safe_dynamics`, its Jacobian from franky's model; factors
        relative to the limits set in the robot); also sets ``arm.brake``, the factors of the brake from
        the scaled twist (:func:`brake_dynamics`)."""
        franky, s = self._franky, arm.state
        model = arm.robot.model
        J = np.asarray(model.zero_jacobian(franky.Frame.EndEffector, s), dtype=float)
        q_measured = np.asarray(s.q, dtype=float)
        ahead = q_measured + np.linalg.pinv(J) @ ee * _JACOBIAN_STEP_S
        # the limits at whichever of the measured and the commanded joints is nearer a joint's end
        q = limiting_joints(q_measured, np.asarray(s.q_d, dtype=float))
        J_ahead = np.asarray(model.zero_jacobian(franky.Frame.EndEffector, ahead, s.F_T_EE, s.EE_T_K), dtype=float)
        margin = self.config.joint_limit_margin
        ramp = arm.cfg.relative_dynamics_factor * arm.smooth  # the smooth motions' acceleration factor, at most (_motion)
        scale, f_acc, f_jerk = joint_safe_dynamics(J, J_ahead, ee, q, arm.accel, arm.jerk, margin, self.watchdog_s, ramp)
        arm.brake = brake_dynamics(J, J_ahead, ee * scale, arm.twist, q, arm.accel, arm.jerk, margin)
        self._warn_range_end(arm, q, scale)
        return scale, f_acc, f_jerk

    def _warn_range_end(self, arm: _Arm, q: np.ndarray, scale: float) -> None:
        """A warning (status()["warnings"] and the log), once per approach, when a joint within
        RANGE_WARN_RAD of its position limit has slowed the arm's motion below half: the object's target needs
        more of that joint than the arm has left (docs/franka.md, "Joint limits")."""
        room = np.minimum(FR3_Q_MAX - q, q - FR3_Q_MIN)
        j = int(np.argmin(room))
        if room[j] >= RANGE_WARN_RAD:
            arm.warned_joint = -1
            return
        if scale < 0.5 and arm.warned_joint != j:
            arm.warned_joint = j
            msg = (f"{self._where(arm)}: joint {j + 1} is {room[j] * 1e3:.0f} mrad from the end of its range: its motion "
                   f"slowed x{scale:.2f} (it stops {_Q_KEEP_OUT * 1e3:.0f} mrad short of it)")
            self.warnings.append(msg)
            del self.warnings[:-MAX_WARNINGS]
            log.warning(msg)

    def _brake(self, arm: _Arm) -> Any:
        """A zero-twist waypoint at the arm's brake factors (``arm.brake``: the largest the joints allow,
        up to the FR3's Cartesian acceleration, not the smooth motions' share)."""
        franky = self._franky
        b_acc, b_jerk = arm.brake
        return franky.CartesianVelocityWaypoint(franky.Twist([0.0] * 3, [0.0] * 3),
                                                relative_dynamics_factor=franky.RelativeDynamicsFactor(1.0, b_acc, b_jerk),
                                                hold_target_duration=franky.Duration(BRAKE_HOLD_MS))

    def _motion(self, arm: _Arm, ee: np.ndarray) -> Any:
        """The arm's motion for one cycle: the EE twist (scaled down if a joint would pass its speed limit),
        reached at the configured dynamics factor (of the configured acceleration limits, ``arm.smooth``
        of those set in the robot) or lower where the joints need it, in no less than
        :func:`shortest_motion_ms` (franky's planner, docs/franka.md "Planner errors"), held for the
        watchdog; then the brake (:meth:`_brake`), which runs when commands stop."""
        franky = self._franky
        scale, f_acc, f_jerk = self._dynamics(arm, ee)
        arm.dynamics = (scale, f_acc, f_jerk)
        f = arm.cfg.relative_dynamics_factor
        ee = ee * scale
        arm.twist = ee
        acc, jerk = min(f * arm.smooth, f_acc), planner_safe_jerk(min(f, f_jerk), arm.brake[1])
        shortest = shortest_motion_ms(arm.accel, arm.jerk, acc, jerk)
        # a waypoint cut before its minimum time would bring back the planner error that time avoids: at
        # very low jerk factors (a joint-limited arm) the waypoint outlasts the watchdog's hold
        go = franky.CartesianVelocityWaypoint(franky.Twist(ee[:3], ee[3:]), relative_dynamics_factor=franky.RelativeDynamicsFactor(1.0, acc, jerk),
                                              minimum_time=franky.Duration(shortest), hold_target_duration=franky.Duration(self.duration_ms),
                                              max_total_duration=franky.Duration(max(self.duration_ms, shortest)))
        return franky.CartesianVelocityWaypointMotion([go, self._brake(arm)])

    def hold(self) -> None:
        """Zero velocity now (decelerating within the limits); raises HardwareError on a fault."""
        self.command(np.zeros((len(self._arms), 6)), self.dt_s)

    def hold_until_rest(self, timeout_s: float) -> bool:
        """:meth:`hold`, then wait up to ``timeout_s`` (at least the zero twist's hold and its brake plus
        0.5 s) until every arm's motion has ended (``contracts.RestingRobot``). The next :meth:`command` then starts a new motion,
        whose success-rate window starts afresh. Returns False at the timeout; raises HardwareError on a
        fault (every arm stopped)."""
        self.hold()  # raises HardwareError after a fault; does nothing once stopped (the arms brake or rest)
        if self._stopped:
            return True
        # at least the zero twist's own hold and its brake, whatever the loop allows (watchdog_periods up to 50)
        deadline = time.monotonic() + max(timeout_s, self.watchdog_s + BRAKE_HOLD_MS * 1e-3 + 0.5)
        rested = True
        for arm in self._arms:
            try:
                rested = arm.robot.join_motion(max(0.0, deadline - time.monotonic())) and rested
            except Exception as err:  # noqa: BLE001  # franky re-raises the motion's own error here (a reflex)
                self._fail(arm, err)
        for arm in self._arms:  # the states at rest: a reflex reported there, or an SDK error reading them, is a fault
            try:
                self._read(arm)
            except HardwareError:
                raise
            except Exception as err:  # noqa: BLE001
                self._fail(arm, err)
        return rested

    def stop(self) -> None:
        """Safe stop, idempotent, in any state: every arm brakes now (:meth:`_brake`: the deceleration the
        FR3's joints allow, not the smooth motions'), waited for up to ``stop_timeout_s``; an arm that does
        not come to rest that way (or has failed) gets libfranka's own stop. Never raises; afterwards
        :meth:`command` sends nothing."""
        with self._lock:
            self._stopped = True
            if self._franky is None:
                return
            franky = self._franky
            braking = []
            for arm in self._arms:
                if arm.robot is None:
                    continue
                try:
                    if self._fault is None and self._moving:
                        arm.robot.move(franky.CartesianVelocityWaypointMotion([self._brake(arm)]), asynchronous=True)
                        arm.twist = np.zeros(6)
                        braking.append(arm)
                    else:
                        arm.robot.stop()
                except Exception:  # noqa: BLE001  # stop must work in any state: fall through to the robot's stop
                    self._robot_stop(arm)
            deadline = time.monotonic() + self.config.stop_timeout_s
            for arm in braking:
                try:
                    if not arm.robot.join_motion(max(0.0, deadline - time.monotonic())):
                        self._robot_stop(arm)
                except Exception:  # noqa: BLE001
                    self._robot_stop(arm)
            self._moving = False

    @staticmethod
    def _robot_stop(arm: _Arm) -> None:
        with contextlib.suppress(Exception):  # a lost connection: the robot's watchdog (the motion's duration) stops it
            arm.robot.stop()

    def _halt(self, message: str) -> None:
        """Record the fault, stop every arm at once, raise HardwareError(message)."""
        if self._fault is None:
            self._fault = message
        for arm in self._arms:
            if arm.robot is not None:
                self._robot_stop(arm)
        self._stopped = True
        self._moving = False
        raise HardwareError(self._fault)

    def _fail(self, arm: _Arm, err: BaseException) -> None:
        franky = self._franky
        text = " ".join(str(err).split())
        names = _names_in(text)
        network = isinstance(err, franky.NetworkException) or "Net" in text or "UDP" in text or "TCP" in text
        if not names and isinstance(err, franky.ControlException):
            try:
                names = error_names(arm.robot.state.last_motion_errors)
            except Exception:  # noqa: BLE001  # the state may be unreadable after a network error
                names = []
        kind = "reflex" if isinstance(err, franky.ControlException) and names else "network error" if network else type(err).__name__
        detail = ", ".join(names) if names else text
        planner = ""
        with contextlib.suppress(Exception):  # a diagnostic: it must never keep the arms from stopping
            planner = planner_detail(text, arm.state, arm.dynamics, arm.twist)
        if planner:
            detail = f"{detail} ({planner})"
        self._halt(f"{self._where(arm)}: {kind}: {detail}; both arms stopped; check the cell, then `dloctl recover`")

    # ------------------------------------------------------------------ recovery (operator action only)
    def recover(self) -> list[str]:
        """libfranka's automatic error recovery on every arm — an explicit operator action (``dloctl
        recover``, a TUI key); the plugin never calls it itself. Returns one line per arm; clears the
        fault if every arm recovered. Raises HardwareError if an arm cannot be reached."""
        lines = []
        ok = True
        for arm in self._arms:
            if arm.robot is None:
                raise HardwareError(f"{self._where(arm)}: not connected (open() first)")
            with contextlib.suppress(Exception):  # the old fault, already reported
                arm.robot.join_motion(max(0.5, self.config.stop_timeout_s))  # consume what the stopped motion left behind ("Move command preempted")
            try:
                before = error_names(arm.robot.state.current_errors)
                done = bool(arm.robot.recover_from_errors())
                for _ in range(_RECOVERY_RETRIES):  # an arm still braking from the stop refuses recovery until it is idle
                    if done:
                        break
                    time.sleep(_RECOVERY_WAIT_S)
                    done = bool(arm.robot.recover_from_errors())
            except Exception as err:  # noqa: BLE001  # any SDK error: recovery failed
                raise HardwareError(f"{self._where(arm)}: recovery failed: {' '.join(str(err).split())}") from None
            ok &= done
            lines.append(f"arm {arm.index} ({arm.cfg.host}): {'recovered' if done else 'NOT recovered'}" + (f" from {', '.join(before)}" if before else ""))
        if ok:
            self._fault = None
            self._stopped = False
        return lines
