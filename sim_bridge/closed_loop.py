"""The scalar closed loop without the wire: sim_bridge's Plant, Estimator and FlightStack (in
OFFBOARD, armed, in the air) and offboard's Controller, one control tick at a time, as SimBridge
runs them in lockstep (the estimate at the end of a tick gives the setpoint of the next).

The reference for offboard's batch simulator (tests/test_batch_sim.py) and for its benchmark
(bench/batch_sim.py): the same parts that fly over UDP, minus the UDP.
"""
from __future__ import annotations

import math

import numpy as np

from offboard.state import VehicleState

from .flight_stack import FlightStack, parse_actuator_target, parse_attitude_target
from .plant import Estimator, EstimateParams, Plant, PlantParams


def setpoint_for_stack(mode: str, sp, t_s: float):
    """The flight stack's parse of the setpoint the controller sends in ``mode``."""
    if mode == "thrust-torque":
        return parse_actuator_target(0, [sp.roll, sp.pitch, sp.yaw, sp.thrust], t_s)
    if mode == "rates":
        return parse_attitude_target(128, (1.0, 0.0, 0.0, 0.0),
                                     (sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s), sp.thrust, None, t_s)
    return parse_attitude_target(7, sp.attitude_quat, (0.0, 0.0, 0.0), sp.thrust, None, t_s)


def fly(controller, plant_params: PlantParams, estimate: EstimateParams, trajectory, ticks: int,
        seed: int = 0) -> np.ndarray:
    """Fly ``ticks`` control periods from rest at the trajectory's first point with the design's
    hover rotor thrusts; the true body state after each tick, (ticks + 1, 13): n e d, vn ve vd,
    qw qx qy qz, p q r."""
    v, ccfg = controller.vehicle, controller.ccfg
    rate = controller.design.rate_hz
    plant = Plant(plant_params, seed=seed)
    hover = controller.mixer.unsaturated(np.array([v.mass_kg * v.gravity_m_s2, 0.0, 0.0, 0.0]))
    ref0 = trajectory.sample(0.0)
    c, s = math.cos(ref0.yaw_rad / 2), math.sin(ref0.yaw_rad / 2)
    plant.set_state(*ref0.position_ned_m, quat=(c, 0.0, 0.0, s), rotors_n=hover)
    est = Estimator(estimate, seed=seed)
    fs = FlightStack(v, control_rate_hz=rate, max_tilt_rad=math.radians(ccfg.max_tilt_deg),
                     max_rate_rad_s=math.radians(ccfg.max_rate_dps))
    fs.estimator_ready, fs.mode = True, "OFFBOARD"
    fs._arm()
    dt = 1.0 / rate
    spt = max(1, int(round(plant_params.physics_rate_hz / rate)))
    e = est.update(plant.snapshot())
    out = np.empty((ticks + 1, 13))
    out[0] = plant.snapshot().as_tuple()[1:]
    for k in range(ticks):
        t = k * dt
        state = VehicleState(t, (e.north_m, e.east_m, e.down_m), (e.vn_m_s, e.ve_m_s, e.vd_m_s),
                             (e.qw, e.qx, e.qy, e.qz), (e.p_rad_s, e.q_rad_s, e.r_rad_s))
        sp = controller.command(state, trajectory.sample(t), dt)
        fs.accept_setpoint(setpoint_for_stack(controller.mode, sp, e.t_s))
        plant.set_rotor_commands(fs.tick(e, plant.on_ground, plant.crashed))
        for _ in range(spt):
            plant.step()
        snap = plant.snapshot()
        out[k + 1] = snap.as_tuple()[1:]
        e = est.update(snap)
    return out
