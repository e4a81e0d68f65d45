"""The designs: seed 001's numbers, LQR/DLQR against scipy's Riccati solvers, LQI disturbance
rejection, the reduced designs, and seed 001's modal analysis."""
import dataclasses
import math
from pathlib import Path

import control
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from offboard.config import LoopSpec, Rotor, load_config
from offboard.design import (augment_integral, default_max_input, design, modal_response, modal_sum, second_order_poles,
                             wrench_model)
from offboard.model import STATE_ORDER, QuadModel

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SEED = load_config(CONFIGS / "seed.toml")
X500 = load_config(CONFIGS / "x500.toml")


def test_seed_001_pole_placement_example():
    d = design(SEED.vehicle, SEED.controller, "poles")
    roll = d.loops["roll"]
    assert SEED.vehicle.inertia_kg_m2[0] == 7e-5
    assert roll.states == ("phi", "p")
    assert np.allclose(roll.K, [0.00175, 0.00049], rtol=1e-9, atol=0)
    poles = sorted(roll.poles, key=lambda p: p.imag)
    assert poles[0] == pytest.approx(complex(-3.5, -3.5707), abs=1e-4)
    assert poles[1] == pytest.approx(complex(-3.5, 3.5707), abs=1e-4)
    k2, k1 = roll.K
    Ix = 7e-5
    assert math.sqrt(k2 / Ix) == pytest.approx(5.0, rel=1e-12)           # wn = sqrt(k2 / Ix)
    assert k1 / (2 * math.sqrt(k2 * Ix)) == pytest.approx(0.7, rel=1e-12)  # zeta = k1 / 2 sqrt(k2 Ix)
    assert roll.zeta == pytest.approx(0.7) and roll.wn_rad_s == pytest.approx(5.0)
    assert roll.overshoot_pct == pytest.approx(4.6, abs=0.05)
    assert roll.settling_s == pytest.approx(1.2, abs=0.05)


def test_seed_001_closed_loop_matrix_and_characteristic_polynomial():
    d = design(SEED.vehicle, SEED.controller, "poles")
    k2, k1 = d.loops["roll"].K
    Ix = 7e-5
    assert np.allclose(d.loops["roll"].A_cl, [[0, 1], [-k2 / Ix, -k1 / Ix]])
    # lambda^2 + k1/Ix lambda + k2/Ix = 0
    assert np.allclose(np.poly(d.loops["roll"].A_cl), [1, k1 / Ix, k2 / Ix])


def test_second_order_poles_formula():
    z, w = 0.7, 5.0
    p = sorted(second_order_poles(z, w), key=lambda c: c.imag)
    assert p[1] == pytest.approx(complex(-z * w, w * math.sqrt(1 - z * z)))


def test_poles_design_blocks_have_both_pairs_and_decouple():
    d = design(SEED.vehicle, SEED.controller, "poles")
    lat = d.loops["lateral"]
    want = np.concatenate([second_order_poles(0.7, 5.0), second_order_poles(0.9, 1.0)])
    assert np.allclose(np.sort_complex(lat.poles), np.sort_complex(want))
    # the full closed loop is the union of the four blocks (seed 001's decoupling)
    blocks = np.concatenate([d.loops[n].poles for n in ("lateral", "longitudinal", "vertical", "yaw")])
    assert np.allclose(np.sort_complex(np.round(d.poles, 8)), np.sort_complex(np.round(blocks, 8)))
    assert np.all(d.poles.real < 0)


def test_seed_001_decoupled_blocks_in_the_12_state_model():
    A, B = wrench_model(SEED.vehicle)
    g, m = SEED.vehicle.gravity_m_s2, SEED.vehicle.mass_kg
    Ix, Iy, Iz = SEED.vehicle.inertia_kg_m2
    idx = {n: STATE_ORDER.index(n) for n in STATE_ORDER}
    blocks = {  # states, input column, A block, B block (seed 001, slips corrected per REFERENCE.md)
        "longitudinal": (("x", "vx", "theta", "q"), 2,
                         [[0, 1, 0, 0], [0, 0, -g, 0], [0, 0, 0, 1], [0, 0, 0, 0]], [0, 0, 0, 1 / Iy]),
        "lateral": (("y", "vy", "phi", "p"), 1,
                    [[0, 1, 0, 0], [0, 0, g, 0], [0, 0, 0, 1], [0, 0, 0, 0]], [0, 0, 0, 1 / Ix]),
        "vertical": (("z", "vz"), 0, [[0, 1], [0, 0]], [0, -1 / m]),   # Z_c = -T (thrust up)
        "spin": (("psi", "r"), 3, [[0, 1], [0, 0]], [0, 1 / Iz]),
    }
    covered = []
    for states, j, Ab, Bb in blocks.values():
        ii = [idx[s] for s in states]
        assert np.allclose(A[np.ix_(ii, ii)], Ab)
        assert np.allclose(B[ii, j], Bb)
        others = [k for k in range(12) if k not in ii]
        assert np.allclose(A[np.ix_(ii, others)], 0)
        assert np.allclose(B[others, j], 0)
        covered += ii
    assert sorted(covered) == list(range(12))


def test_open_loop_roll_error_grows():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    x = scipy.linalg.expm(A * 3.0) @ np.array([0.0, 0.1])   # phi(t) = phi'(0) t + phi(0)
    assert x[0] == pytest.approx(0.3)


def test_lqr_matches_scipy_riccati_and_is_stable():
    d = design(X500.vehicle, X500.controller, "lqr")
    A, B = wrench_model(X500.vehicle)
    max_state = d.spec["max_state"]
    max_input = d.spec["max_input"]
    Q = np.diag([1 / max_state[s] ** 2 for s in STATE_ORDER])
    R = np.diag([1 / max_input[u] ** 2 for u in ("T", "Mx", "My", "Mz")])
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    assert np.allclose(d.K, np.linalg.solve(R, B.T @ P), rtol=1e-6, atol=1e-9)
    assert np.all(np.linalg.eigvals(A - B @ d.K).real < 0)
    assert d.controllability.controllable


def test_dlqr_is_zoh_discretized_and_stable():
    d = design(X500.vehicle, X500.controller, "dlqr")
    A, B = wrench_model(X500.vehicle)
    dt = 1 / X500.controller.rate_hz
    assert d.dt_s == pytest.approx(dt)
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((4, 16))]]) * dt)
    assert np.allclose(d.A, M[:12, :12]) and np.allclose(d.B, M[:12, 12:])
    assert np.all(np.abs(np.linalg.eigvals(d.A - d.B @ d.K)) < 1)
    Q = np.diag([1 / d.spec["max_state"][s] ** 2 for s in STATE_ORDER])
    R = np.diag([1 / d.spec["max_input"][u] ** 2 for u in ("T", "Mx", "My", "Mz")])
    P = scipy.linalg.solve_discrete_are(d.A, d.B, Q, R)
    K = np.linalg.solve(R + d.B.T @ P @ d.B, d.B.T @ P @ d.A)
    assert np.allclose(d.K, K, rtol=1e-6, atol=1e-9)


def _simulate_linear(d, r_body, t_end=25.0):
    """Integrate the hover linearization under u = -K e with a constant body force."""
    A, B = wrench_model(X500.vehicle)
    m = X500.vehicle.mass_kg

    def rhs(_t, x):
        z = x[:12]
        e = np.concatenate([z, x[12:]]) if d.kind == "lqi" else z
        w = -d.K @ e
        dz = A @ z + B @ w
        dz[6:9] += np.asarray(r_body) / m
        return np.concatenate([dz, z[[0, 1, 2, 5]]]) if d.kind == "lqi" else dz

    x0 = np.zeros(16 if d.kind == "lqi" else 12)
    return solve_ivp(rhs, (0, t_end), x0, rtol=1e-8, atol=1e-10).y[:, -1]


def test_lqi_rejects_a_constant_force_lqr_does_not():
    force = [0.8, -0.5, 1.5]   # N, body frame (at hover body = world up to heading)
    lqr_end = _simulate_linear(design(X500.vehicle, X500.controller, "lqr"), force)
    lqi_end = _simulate_linear(design(X500.vehicle, X500.controller, "lqi"), force)
    assert np.max(np.abs(lqr_end[:3])) > 0.01
    assert np.max(np.abs(lqi_end[:3])) < 1e-4


def test_lqi_rejects_a_constant_force_on_the_nonlinear_model():
    d = design(X500.vehicle, X500.controller, "lqi")
    model = QuadModel(X500.vehicle)
    force, moment = np.array([0.8, -0.5, 1.5]), np.array([0.0, 0.0, 0.02])

    def rhs(_t, x):
        z = x[:12]
        w = d.u_trim - d.K @ x
        return np.concatenate([model.f_wrench(z, w, r=force, n=moment), z[[0, 1, 2, 5]]])

    end = solve_ivp(rhs, (0, 30), np.zeros(16), rtol=1e-8, atol=1e-10).y[:, -1]
    assert np.max(np.abs(end[[0, 1, 2, 5]])) < 1e-3


def test_integral_augmentation():
    A, B = wrench_model(X500.vehicle)
    Aa, Ba = augment_integral(A, B)
    assert Aa.shape == (16, 16) and Ba.shape == (16, 4)
    assert Aa[12, 0] == 1 and Aa[13, 1] == 1 and Aa[14, 2] == 1 and Aa[15, 5] == 1


@pytest.mark.parametrize("kind,n_states,inputs", [("rates", 9, ("T", "p", "q", "r")),
                                                  ("attitude", 6, ("T", "phi", "theta"))])
def test_reduced_designs(kind, n_states, inputs):
    d = design(X500.vehicle, X500.controller, kind)
    assert d.K.shape == (len(inputs), n_states) and d.input_order == inputs
    assert np.all(d.poles.real < 0) and d.controllability.controllable
    assert d.u_trim[0] == pytest.approx(X500.vehicle.hover_thrust_n)


def test_rates_design_flies_the_nonlinear_model_with_an_ideal_rate_loop():
    d = design(X500.vehicle, X500.controller, "rates")
    model = QuadModel(X500.vehicle)
    tau = 0.02   # rate loop modeled as a fast first-order lag

    def rhs(_t, x):
        z = x[:12]
        u = d.u_trim - d.K @ z[:9]
        w = np.array([u[0], 0, 0, 0])
        dz = model.f_wrench(z, w)
        dz[9:12] = (u[1:] - z[9:12]) / tau
        return dz

    z0 = np.zeros(12)
    z0[:3] = [1.0, -0.5, 0.3]
    end = solve_ivp(rhs, (0, 15), z0, rtol=1e-7, atol=1e-9).y[:, -1]
    assert np.max(np.abs(end[:3])) < 1e-2


def test_modal_form_equals_the_natural_response():
    d = design(SEED.vehicle, SEED.controller, "poles")
    for name in ("roll", "lateral"):
        A_cl = d.loops[name].A_cl
        x0 = np.zeros(A_cl.shape[0])
        x0[0] = 0.1
        t = np.linspace(0, 3, 50)
        m = modal_response(A_cl, x0, t)
        assert np.allclose(A_cl @ m.eigenvectors, m.eigenvectors * m.eigenvalues)
        assert np.allclose(m.x, modal_sum(m), atol=1e-9)
        assert np.allclose(m.x[:, 10], scipy.linalg.expm(A_cl * t[10]) @ x0, atol=1e-9)


def test_warnings_for_poor_damping_and_too_fast_loops():
    c = dataclasses.replace(SEED.controller, poles={**SEED.controller.poles, "roll": LoopSpec(0.2, 5.0),
                                                    "yaw": LoopSpec(0.8, 300.0)}, rate_hz=100.0)
    d = design(SEED.vehicle, c, "poles")
    text = " ".join(d.warnings)
    assert "roll: poorly damped" in text and "yaw: too fast for the loop rate" in text


def _step_by_hand(A: np.ndarray, B: np.ndarray, t_end_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """y = x[0] of dx/dt = A x + B (unit step from rest), exact per step: the matrix exponential
    of [[A, B], [0, 0]] (Van Loan), no python-control."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B[:, 0]
    E = scipy.linalg.expm(M * dt_s)
    Phi, Gam = E[:n, :n], E[:n, n]
    t = np.arange(0.0, t_end_s, dt_s)
    x, y = np.zeros(n), np.empty(len(t))
    for i in range(len(t)):
        y[i] = x[0]
        x = Phi @ x + Gam
    return t, y


def test_step_metrics_match_a_step_response_integrated_by_hand():
    d = design(X500.vehicle, X500.controller, "lqr")
    for loop in d.loops.values():
        A, B = loop.A_cl, loop.B_ref
        y_ss = float(-np.linalg.solve(A, B)[0, 0])           # the final value, from A and B alone
        dt = loop.settling_s / 4000
        t, y = _step_by_hand(A, B, 3 * loop.settling_s, dt)
        overshoot = max(0.0, (y.max() - y_ss) / y_ss * 100.0)
        outside = np.nonzero(np.abs(y - y_ss) > 0.02 * abs(y_ss))[0]
        settling = t[outside[-1] + 1]
        assert loop.overshoot_pct == pytest.approx(overshoot, abs=0.05), loop.name
        # Rise time 10 % -> 90 % of the final value (first crossings). python-control finds the
        # crossings on its default time grid, coarser than this one: up to 3 % off (yaw, measured).
        rise = t[np.argmax(y >= 0.9 * y_ss)] - t[np.argmax(y >= 0.1 * y_ss)]
        assert loop.rise_s == pytest.approx(rise, rel=0.04), loop.name
        # python-control's own time grid puts its settling time up to a grid step later.
        assert loop.settling_s == pytest.approx(settling, rel=0.03), loop.name


def test_the_bryson_thrust_limit_takes_every_rotor_of_a_custom_geometry():
    # Half the thrust headroom: (n u_max - m g) / 2 with the vehicle's n rotors, six here.
    rotors = tuple(Rotor(0.3 * math.cos(k * math.pi / 3), 0.3 * math.sin(k * math.pi / 3), 1 if k % 2 else -1)
                   for k in range(6))
    hexa = dataclasses.replace(X500.vehicle, geometry="custom", rotors=rotors)
    limits = default_max_input(hexa, ("T",), X500.controller)
    assert limits["T"] == pytest.approx(0.5 * (6 * hexa.max_rotor_thrust_n - hexa.hover_thrust_n))


def test_lqi_is_python_controls_integral_action_on_the_plain_model(monkeypatch):
    # The wrench LQI (like the reduced designs with integral = true) hands python-control the
    # 12-state model and the integral selector C (x, y, z, psi); it does not augment by hand.
    calls = []
    real = control.lqr

    def spy(A, B, Q, R, **kw):
        calls.append((np.shape(A), kw.get("integral_action")))
        return real(A, B, Q, R, **kw)

    monkeypatch.setattr(control, "lqr", spy)
    d = design(X500.vehicle, X500.controller, "lqi")
    (shape, C), = calls
    assert shape == (12, 12) and C is not None
    assert [STATE_ORDER[j] for j in np.argmax(C, axis=1)] == ["x", "y", "z", "psi"]
    assert d.state_order[12:] == ("int_x", "int_y", "int_z", "int_psi") and d.K.shape == (4, 16)


@pytest.mark.parametrize("kind", ["poles", "lqr", "dlqr", "lqi", "rates", "attitude"])
@pytest.mark.parametrize("integral", [False, True])
def test_a_stored_gain_on_its_model_reproduces_the_design(kind, integral):
    # design_from_gains builds the same model the design computed K on: the closed loop of the
    # designed K, taken as stored, has the design's poles and loop metrics.
    from offboard.design import design_from_gains
    ccfg = dataclasses.replace(X500.controller, integral=integral)
    d = design(X500.vehicle, ccfg, kind)
    stored = design_from_gains(X500.vehicle, ccfg, kind, d.K, d.spec)
    assert stored.from_gains and stored.state_order == d.state_order and stored.input_order == d.input_order
    np.testing.assert_allclose(stored.poles, d.poles, rtol=1e-9)
    np.testing.assert_allclose(stored.A, d.A)
    np.testing.assert_allclose(stored.B, d.B)
    for name, loop in d.loops.items():
        if kind == "poles" and name in ("roll", "pitch"):
            continue           # the poles design reports these loops designed alone
        assert stored.loops[name].settling_s == pytest.approx(loop.settling_s, nan_ok=True), name


def test_a_pure_second_order_loop_has_the_textbook_overshoot():
    # Seed 001's roll loop (phi, p) placed at (zeta, wn) has no zero: its step response is
    # wn^2 / (s^2 + 2 zeta wn s + wn^2), whose overshoot is 100 exp(-zeta pi / sqrt(1 - zeta^2)).
    spec = SEED.controller.poles.get("roll", LoopSpec(0.7, 8.0))
    loop = design(SEED.vehicle, SEED.controller, "poles").loops["roll"]
    zeta = spec.zeta
    assert loop.overshoot_pct == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta ** 2)), abs=0.05)
    assert loop.zeta == pytest.approx(zeta) and loop.wn_rad_s == pytest.approx(spec.wn_rad_s)
