"""Telemetry messages built from the estimate and the flight stack, as PX4 fills them.

Every message carries SIMULATION time (time_boot_ms / time_usec), so a controller can run its
trajectory on vehicle time whatever the clock mode. Frames: LOCAL_POSITION_NED and the quaternion
are NED / FRD body -> world; ODOMETRY's velocity is in the body frame (child frame BODY_FRD),
as PX4 sends it. GLOBAL_POSITION_INT comes from the local position around the home with a flat
earth (fine for the few kilometres a simulated flight covers).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.link.param_wire import decode_param_value, int_to_wire

from .mavlink_endpoints import mavlink as M

EARTH_RADIUS_M = 6378137.0
NAN = float("nan")

# SYS_STATUS sensor bits reported present, enabled and healthy (what MAVSDK's health() reads).
SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK

CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                # Formerly SET_ACTUATOR_TARGET (MAVLink renamed the bit when PX4 dropped the
                # message): sim_bridge takes SET_ACTUATOR_CONTROL_TARGET, and says so, so that
                # offboard decides from what the vehicle claims (offboard.link.px4.mode_refusal).
                | M.MAV_PROTOCOL_CAPABILITY_RESERVED3)


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_global(self, north_m: float, east_m: float, down_m: float) -> tuple[int, int, int]:
        """(lat 1e-7 deg, lon 1e-7 deg, alt mm AMSL) of a local NED point."""
        lat = self.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.alt_m - down_m) * 1000.0))


def ms(t_s: float) -> int:
    return int(t_s * 1000.0 + 1e-6) & 0xFFFFFFFF


def us(t_s: float) -> int:
    return int(t_s * 1e6 + 0.5)


def _yaw(e) -> float:
    return math.atan2(2.0 * (e.qw * e.qz + e.qx * e.qy), 1.0 - 2.0 * (e.qy * e.qy + e.qz * e.qz))


def attitude(e):
    roll, pitch, yaw = e.euler_rad()
    return M.MAVLink_attitude_message(ms(e.t_s), roll, pitch, yaw, e.p_rad_s, e.q_rad_s, e.r_rad_s)


def attitude_quaternion(e):
    return M.MAVLink_attitude_quaternion_message(ms(e.t_s), e.qw, e.qx, e.qy, e.qz, e.p_rad_s, e.q_rad_s,
                                                 e.r_rad_s, [0.0, 0.0, 0.0, 0.0])


def local_position_ned(e):
    return M.MAVLink_local_position_ned_message(ms(e.t_s), e.north_m, e.east_m, e.down_m, e.vn_m_s,
                                                e.ve_m_s, e.vd_m_s)


def odometry(e):
    # Velocity rotated into the body frame: v_b = R^T v_n.
    w, x, y, z = e.qw, e.qx, e.qy, e.qz
    a, b, c = e.vn_m_s, e.ve_m_s, e.vd_m_s
    vbx = (1 - 2 * (y * y + z * z)) * a + 2 * (x * y + w * z) * b + 2 * (x * z - w * y) * c
    vby = 2 * (x * y - w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z + w * x) * c
    vbz = 2 * (x * z + w * y) * a + 2 * (y * z - w * x) * b + (1 - 2 * (x * x + y * y)) * c
    cov = [NAN] + [0.0] * 20
    return M.MAVLink_odometry_message(us(e.t_s), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD,
                                      e.north_m, e.east_m, e.down_m, [w, x, y, z], vbx, vby, vbz,
                                      e.p_rad_s, e.q_rad_s, e.r_rad_s, cov, cov, 0,
                                      M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def global_position_int(e, home: Home):
    lat, lon, alt = home.to_global(e.north_m, e.east_m, e.down_m)
    hdg = int(round(math.degrees(_yaw(e)) * 100.0)) % 36000
    return M.MAVLink_global_position_int_message(ms(e.t_s), lat, lon, alt, int(round(-e.down_m * 1000.0)),
                                                 _i16(e.vn_m_s * 100), _i16(e.ve_m_s * 100),
                                                 _i16(e.vd_m_s * 100), hdg)


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(round(v))))


def gps_raw_int(e, home: Home):
    lat, lon, alt = home.to_global(e.north_m, e.east_m, e.down_m)
    vel = int(round(math.hypot(e.vn_m_s, e.ve_m_s) * 100.0))
    cog = int(round(math.degrees(math.atan2(e.ve_m_s, e.vn_m_s)) * 100.0)) % 36000 if vel > 0 else 65535
    return M.MAVLink_gps_raw_int_message(us(e.t_s), M.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120,
                                         min(vel, 65534), cog, 12)


def highres_imu(e, home: Home):
    alt = home.alt_m - e.down_m
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    # Earth field about (0.21, 0.01, 0.43) gauss NED, in the body frame.
    w, x, y, z = e.qw, e.qx, e.qy, e.qz
    a, b, c = 0.21, 0.01, 0.43
    mx = (1 - 2 * (y * y + z * z)) * a + 2 * (x * y + w * z) * b + 2 * (x * z - w * y) * c
    my = 2 * (x * y - w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z + w * x) * c
    mz = 2 * (x * z + w * y) * a + 2 * (y * z - w * x) * b + (1 - 2 * (x * x + y * y)) * c
    return M.MAVLink_highres_imu_message(us(e.t_s), e.acc_x_m_s2, e.acc_y_m_s2, e.acc_z_m_s2, e.p_rad_s,
                                         e.q_rad_s, e.r_rad_s, mx, my, mz, pressure_hpa, 0.0, alt, 25.0,
                                         0x1FFF, 0)


def vfr_hud(e, home: Home, throttle: float):
    gs = math.hypot(e.vn_m_s, e.ve_m_s)
    hdg = int(round(math.degrees(_yaw(e)))) % 360
    return M.MAVLink_vfr_hud_message(gs, gs, hdg, int(round(100 * min(max(throttle, 0.0), 1.0))),
                                     home.alt_m - e.down_m, -e.vd_m_s)


def attitude_target(t_s: float, out):
    return M.MAVLink_attitude_target_message(ms(t_s), 0, list(out.quat_sp), *out.rates_sp, out.thrust_norm)


def position_target_local_ned(t_s: float, out):
    return M.MAVLink_position_target_local_ned_message(
        ms(t_s), M.MAV_FRAME_LOCAL_NED, 0b110111000000, *out.position_sp, *out.velocity_sp,
        0.0, 0.0, 0.0, 0.0, 0.0)


def sys_status(estimator_ready: bool, crashed: bool, cells: int, remaining_pct: int, load_permille: int):
    health = SENSORS
    if estimator_ready and not crashed:
        health |= PREARM
    present = SENSORS | PREARM
    voltage_mv = int(cells * (3.7 + 0.5 * remaining_pct / 100.0) * 1000)
    return M.MAVLink_sys_status_message(present, present, health, load_permille, voltage_mv, -1, remaining_pct,
                                        0, 0, 0, 0, 0, 0)


def extended_sys_state(landed_state: int):
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed_state)


def battery_status(cells: int, remaining_pct: int):
    v = [int((3.7 + 0.5 * remaining_pct / 100.0) * 1000)] * cells + [65535] * (10 - cells)
    return M.MAVLink_battery_status_message(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, v,
                                            -1, -1, -1, remaining_pct)


def home_position(home: Home, t_s: float):
    lat, lon, alt = home.to_global(0.0, 0.0, 0.0)
    return M.MAVLink_home_position_message(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                           us(t_s))


# v1.13.0 release: the PX4 whose MAVLink receiver still took SET_ACTUATOR_CONTROL_TARGET, as this
# simulator does (and says with CAPABILITIES, which offboard.link.px4.mode_refusal reads).
SIM_FLIGHT_SW_VERSION = 0x010D00FF


def autopilot_version(sysid: int):
    uid2 = [0] * 18
    return M.MAVLink_autopilot_version_message(
        CAPABILITIES, SIM_FLIGHT_SW_VERSION, SIM_FLIGHT_SW_VERSION, 0, 0, list(b"simbrdg\0"), [0] * 8, [0] * 8, 0x26AC, 0x0011,
        0x53494D0000000000 | sysid, uid2)


def statustext(severity: int, text: str):
    return M.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


def command_ack(command: int, result: int, target_system: int, target_component: int):
    return M.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component)


def param_value(name: str, value: float, is_int: bool, count: int, index: int):
    if is_int:
        # PX4 encodes integer parameters bytewise in the float field.
        wire = int_to_wire(int(value))
        ptype = M.MAV_PARAM_TYPE_INT32
    else:
        wire, ptype = float(value), M.MAV_PARAM_TYPE_REAL32
    return M.MAVLink_param_value_message(name.encode("ascii"), wire, ptype, count, index)


def decode_param(value: float, param_type: int) -> float:
    """The value of a PARAM_SET: integers arrive bytewise (PX4); floats as they are."""
    return decode_param_value(value, param_type, bytewise=True)
