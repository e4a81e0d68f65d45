"""The batch closed loop as one compiled kernel per control tick (numba): estimate, controller,
flight stack, mixer, plant and metrics fused per trial.

:meth:`offboard.batch_sim.BatchClosedLoop.run` with ``backend="fused"`` comes here. Per tick, the
numpy path makes some hundred numpy calls over the trials (each a pass over memory, and a few
microseconds of Python); this kernel takes each living trial once, keeps its numbers in registers
from the estimate to the metrics, and writes back its state. It is the numpy path's arithmetic
per trial, in the same order, except that the cosine and sine of an angle it has just computed
from a ratio (the heading, the reference tilt, the yaw error) are taken from that ratio, and the
largest tilt is kept as its cosine: scalar transcendental calls are dear where numpy's are SIMD.
The two agree to round-off (``tests/test_batch_sim.py``); its
constants are read from the same objects the numpy path reads them from (the scalar
:class:`~offboard.controller.Controller` through :class:`~offboard.batch_sim.BatchController`,
:class:`~offboard.batch_sim.BatchFlightStack`, :class:`~offboard.batch_sim.BatchMixer`,
:class:`~offboard.batch_sim.PlantConstants`), so each keeps one owner; the plant's RK4 is
:func:`offboard.batch_sim._rk4_trial` itself.

The random numbers (estimate noise, gusts) are drawn here in Python from the same Generator, in
the same order and shapes as the numpy path draws them (a (12, living) block for each estimate,
a (3, living) block for each gust update), and passed in: the same seed gives the same trials on
either path. One compiled call per control tick is what that costs: a failing trial changes the
shapes of the draws that follow.
"""
from __future__ import annotations

import math

import numpy as np

from . import batch_sim as bs
from .controller import SAT_TOL
from .inner_loops import RATE_INTEGRAL_LIMIT

MODE_CODES = {"thrust-torque": 0, "rates": 1, "attitude": 2}
# Controller scalars (cc), in this order.
(C_MODE, C_HAS_I, C_EXMAX, C_EYMAX, C_FF, C_KV, C_M, C_G, C_TILT, C_LAG, C_KW, C_TMIN, C_TMAX, C_MAXCOLL,
 C_TPN, C_MAXRATE, C_UMAX_MIX, C_VTAU, C_JUMP, C_RATES_FF, C_N) = range(21)
# Flight stack scalars (fc), in this order.
(F_KATT, F_KATTYAW, F_KRATE, F_KIRATE, F_ILIM, F_IX, F_IY, F_IZ, F_MAXCOLL, F_MX, F_MY, F_MZ, F_MAXRATE,
 F_UMAX_PLANT, F_N) = range(15)
# Metrics rows (met).
M_SUMSQ, M_MAXERR, M_FINAL, M_TILT, M_SPEED, M_SATTICKS, M_RUN, M_LONGEST, M_COUNT, M_N = range(10)
# Reference rows (refs, one column per tick).
R_POS, R_VEL, R_ACC, R_JERK, R_YAW, R_YAWRATE, R_N = 0, 3, 6, 9, 12, 13, 14

_compiled = None
_rk4_trial = bs._rk4_trial      # the plant's one copy; compiled by kernel()


def _shift_interval(base, d, umax):  # pragma: no cover - compiled
    """BatchMixer._shift_interval of one trial: the s with 0 <= base + s d <= umax."""
    lo, hi = -math.inf, math.inf
    bad = False
    for j in range(base.shape[0]):
        b, dj = base[j], d[j]
        if dj > 1e-12:
            lo = max(lo, -b / dj)
            hi = min(hi, (umax - b) / dj)
        elif dj < -1e-12:
            lo = max(lo, (umax - b) / dj)
            hi = min(hi, -b / dj)
        elif not (0.0 <= b <= umax):
            bad = True
    if bad:
        return math.inf, -math.inf
    return lo, hi


def _mix(P, umax, t_dir, T, mx, my, mz, out, u_rp, u_yaw, u_tmp, cs):  # pragma: no cover - compiled
    """BatchMixer.mix of one trial into ``out`` (rotor thrusts, N); ``u_rp`` .. ``cs`` scratch."""
    nr = P.shape[0]
    fits = True
    for j in range(nr):
        rpt = P[j, 0] * T + P[j, 1] * mx + P[j, 2] * my
        u = rpt + P[j, 3] * mz
        fits = fits and (0.0 <= rpt) and (rpt <= umax) and (0.0 <= u) and (u <= umax)
        out[j] = u
    if fits:
        return
    # BatchMixer._mix_saturated (closed form: every rotor lifts): roll/pitch, collective, yaw.
    for j in range(nr):
        u_rp[j] = P[j, 1] * mx + P[j, 2] * my
        u_yaw[j] = P[j, 3] * mz
    lo, hi = _shift_interval(u_rp, t_dir, umax)
    if lo > hi:
        for j in range(nr):
            cs[j] = u_rp[j] / t_dir[j]
        alpha = math.inf
        for j in range(nr):
            for i in range(nr):
                gap = cs[j] - cs[i]
                if gap > 0:
                    alpha = min(alpha, umax / (t_dir[j] * gap))
        alpha = min(1.0, alpha)
        for j in range(nr):
            u_rp[j] = alpha * u_rp[j]
        lo, hi = _shift_interval(u_rp, t_dir, umax)
    thrust = min(max(T, lo), hi)
    for j in range(nr):
        u_tmp[j] = u_rp[j] + thrust * t_dir[j]
    lo, hi = _shift_interval(u_tmp, u_yaw, umax)
    k = min(max(1.0, lo), hi) if lo <= hi else 0.0
    k = min(max(k, 0.0), 1.0)
    for j in range(nr):
        out[j] = min(max(u_tmp[j] + k * u_yaw[j], 0.0), umax)


def _tick(k, spt, h, dt, act, noise, gust_at, gust_rand, refs,
          cc, K, idx, bounds, P, t_dir, G, mt, fc, env,
          m_inv, g, ix, iy, iz, cx, cy, cz, kl, kq, kr, fx0, fy0, fz0, nx, ny, nz, A, alpha, gust_a, gust_b,
          wind, x, rotors, cmd, gust, hist, lag, noisy, nstd, pbias, integ, cbias, roff, last, irate,
          met, code, rec_slot, trace):  # pragma: no cover - compiled
    """Control tick ``k`` of every living trial (``act``): estimate, command, flight stack,
    ``spt`` physics steps of ``h`` s, envelope and metrics, in place. Returns how many failed."""
    nr = rotors.shape[0]
    H = hist.shape[0]
    ns = idx.shape[0]
    nu_k = K.shape[0]
    mode = int(cc[C_MODE])
    has_i = cc[C_HAS_I] != 0.0
    use_noise = noise.shape[1] > 0
    nu = gust_at.shape[0]
    full = np.empty(16)
    U = np.empty(4)
    W = np.empty(4)
    ach = np.empty(4)
    rot = np.empty(nr)
    s1 = np.empty(nr)
    s2 = np.empty(nr)
    s3 = np.empty(nr)
    s4 = np.empty(nr)
    xr, yr, zr = refs[R_POS, k], refs[R_POS + 1, k], refs[R_POS + 2, k]
    vxr, vyr, vzr = refs[R_VEL, k], refs[R_VEL + 1, k], refs[R_VEL + 2, k]
    an0, ae0, ad0 = refs[R_ACC, k], refs[R_ACC + 1, k], refs[R_ACC + 2, k]
    jn0, je0, jd0 = refs[R_JERK, k], refs[R_JERK + 1, k], refs[R_JERK + 2, k]
    yaw_ref, yaw_rate_ref = refs[R_YAW, k], refs[R_YAWRATE, k]
    rn1, re1, rd1 = refs[R_POS, k + 1], refs[R_POS + 1, k + 1], refs[R_POS + 2, k + 1]
    # What every trial shares this tick: the reference yaw's cosine and sine (for the yaw error
    # and the attitude setpoint), the tilt limit's.
    cyr, syr = math.cos(yaw_ref), math.sin(yaw_ref)
    cyr2, syr2 = math.cos(yaw_ref / 2), math.sin(yaw_ref / 2)
    lim_t = cc[C_TILT]
    slim, clim = math.sin(lim_t), math.cos(lim_t)
    # Below this cosine of the tilt the envelope's tilt test is made exactly; above it the tilt is
    # surely inside (the margin is far above round-off).
    cos_guard = math.cos(math.radians(env[0])) + 1e-9
    failed = 0
    for jj in range(act.shape[0]):
        i = act[jj]
        # --- the estimate (BatchClosedLoop._estimate) ---
        row = (k - min(lag[i], k)) % H
        pn, pe, pd = hist[row, 0, i], hist[row, 1, i], hist[row, 2, i]
        vn, ve, vd = hist[row, 3, i], hist[row, 4, i], hist[row, 5, i]
        qw, qx, qy, qz = hist[row, 6, i], hist[row, 7, i], hist[row, 8, i], hist[row, 9, i]
        p, q, r = hist[row, 10, i], hist[row, 11, i], hist[row, 12, i]
        if use_noise and noisy[i]:
            dx = (noise[0, jj] * nstd[2, i]) / 2
            dy = (noise[1, jj] * nstd[2, i]) / 2
            dz = (noise[2, jj] * nstd[2, i]) / 2
            w_, x_, y_, z_ = qw, qx, qy, qz
            qw = w_ - x_ * dx - y_ * dy - z_ * dz
            qx = x_ + w_ * dx + y_ * dz - z_ * dy
            qy = y_ + w_ * dy - x_ * dz + z_ * dx
            qz = z_ + w_ * dz + x_ * dy - y_ * dx
            nq = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw * nq, qx * nq, qy * nq, qz * nq
            pn = pn + pbias[0, i] + noise[3, jj] * nstd[0, i]
            pe = pe + pbias[1, i] + noise[4, jj] * nstd[0, i]
            pd = pd + pbias[2, i] + noise[5, jj] * nstd[0, i]
            vn = vn + noise[6, jj] * nstd[1, i]
            ve = ve + noise[7, jj] * nstd[1, i]
            vd = vd + noise[8, jj] * nstd[1, i]
            p = p + noise[9, jj] * nstd[3, i]
            q = q + noise[10, jj] * nstd[3, i]
            r = r + noise[11, jj] * nstd[3, i]
        # --- the controller (BatchController.command; cos/sin of known angles by algebra) ---
        phi = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
        theta = math.asin(min(max(2.0 * (qw * qy - qz * qx), -1.0), 1.0))
        ya, yb = 2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)
        psi = math.atan2(ya, yb)
        # cos and sin of psi without the trigonometry (equal to round-off): the numpy path's
        # transcendental calls are SIMD, here they would be most of the controller's time.
        yn = math.sqrt(ya * ya + yb * yb)
        if yn > 0.0:
            c, s = yb / yn, ya / yn
        else:
            c, s = math.cos(psi), math.sin(psi)
        if k > 0 and dt > 0.0:      # EstimateConditioner.update
            lx, ly, lz, lvx, lvy, lvz = last[0, i], last[1, i], last[2, i], last[3, i], last[4, i], last[5, i]
            jx = pn - lx - 0.5 * (vn + lvx) * dt
            jy = pe - ly - 0.5 * (ve + lvy) * dt
            jz = pd - lz - 0.5 * (vd + lvz) * dt
            jump = jx * jx + jy * jy + jz * jz > cc[C_JUMP] * cc[C_JUMP]
            if jump:
                roff[0, i] += jx
                roff[1, i] += jy
                roff[2, i] += jz
            elif cc[C_VTAU] > 0.0:
                kb = min(1.0, dt / cc[C_VTAU])
                cbias[0, i] = cbias[0, i] + kb * ((vn - (pn - lx) / dt) - cbias[0, i])
                cbias[1, i] = cbias[1, i] + kb * ((ve - (pe - ly) / dt) - cbias[1, i])
                cbias[2, i] = cbias[2, i] + kb * ((vd - (pd - lz) / dt) - cbias[2, i])
        last[0, i], last[1, i], last[2, i], last[3, i], last[4, i], last[5, i] = pn, pe, pd, vn, ve, vd
        vn, ve, vd = vn - cbias[0, i], ve - cbias[1, i], vd - cbias[2, i]
        xr_, yr_, zr_ = xr + roff[0, i], yr + roff[1, i], zr + roff[2, i]
        dxn, dyn = pn - xr_, pe - yr_
        ex, ey, ez = c * dxn + s * dyn, -s * dxn + c * dyn, pd - zr_
        dvn, dve = vn - vxr, ve - vyr
        evx, evy, evz = c * dvn + s * dve, -s * dvn + c * dve, vd - vzr
        sd, cd = s * cyr - c * syr, c * cyr + s * syr      # sin and cos of psi - yaw_ref
        e_psi = math.atan2(sd, cd)
        ex = min(max(ex, -cc[C_EXMAX]), cc[C_EXMAX])
        ey = min(max(ey, -cc[C_EYMAX]), cc[C_EYMAX])
        if cc[C_FF] != 0.0:
            an, ae, ad = an0, ae0, ad0
            jn, je, jd = jn0, je0, jd0
            kv = cc[C_KV]
            if kv != 0.0:
                jn, je, jd = jn + kv * an, je + kv * ae, jd + kv * ad
                an, ae, ad = an + kv * vxr, ae + kv * vyr, ad + kv * vzr
            af, ar_ = c * an + s * ae, -s * an + c * ae
            vzf = cc[C_G] - ad
            a3 = math.sqrt(af * af + ar_ * ar_ + vzf * vzf)
            t_ff = cc[C_M] * a3
            hh = math.sqrt(af * af + vzf * vzf)
            theta_ref = math.atan2(-af, vzf)
            phi_ref = math.atan2(ar_, hh)
            daf = c * jn + s * je + yaw_rate_ref * ar_
            dar = -s * jn + c * je - yaw_rate_ref * af
            h2 = af * af + vzf * vzf
            theta_rate = (vzf * -daf - (-af) * -jd) / h2
            dh = ((-af) * -daf + vzf * -jd) / hh
            phi_rate = (hh * dar - ar_ * dh) / (h2 + ar_ * ar_)
            # sin and cos of the reference tilt from the thrust direction (or the limit's).
            if abs(theta_ref) > lim_t:
                theta_ref, theta_rate = math.copysign(lim_t, theta_ref), 0.0
                st, ct = math.copysign(slim, theta_ref), clim
            elif hh > 0.0:
                st, ct = -af / hh, vzf / hh
            else:
                st, ct = math.sin(theta_ref), math.cos(theta_ref)
            if abs(phi_ref) > lim_t:
                phi_ref, phi_rate = math.copysign(lim_t, phi_ref), 0.0
                sf, cf = math.copysign(slim, phi_ref), clim
            elif a3 > 0.0:
                sf, cf = ar_ / a3, hh / a3
            else:
                sf, cf = math.sin(phi_ref), math.cos(phi_ref)
            p_ref = phi_rate - st * yaw_rate_ref
            q_ref = cf * theta_rate + sf * ct * yaw_rate_ref
            r_ref = -sf * theta_rate + cf * ct * yaw_rate_ref
        else:
            t_ff, phi_ref, theta_ref = 0.0 + cc[C_M] * cc[C_G], 0.0, 0.0
            phi_rate = theta_rate = 0.0
            p_ref, q_ref, r_ref = 0.0, 0.0, 0.0 + yaw_rate_ref
        full[0], full[1], full[2] = ex, ey, ez
        full[3], full[4], full[5] = phi - phi_ref, theta - theta_ref, e_psi
        full[6], full[7], full[8] = evx, evy, evz
        full[9], full[10], full[11] = p - p_ref, q - q_ref, r - r_ref
        if has_i:
            i0, i1 = integ[0, i], integ[1, i]
            full[12], full[13] = c * i0 + s * i1, -s * i0 + c * i1
            full[14], full[15] = integ[2, i], integ[3, i]
        for a in range(4):      # the design's inputs (an attitude design may have 3: T, phi, theta)
            acc = 0.0
            if a < nu_k:
                for b in range(ns):
                    acc += K[a, b] * full[idx[b]]
            U[a] = -acc
        U[0] += t_ff
        if cc[C_RATES_FF] != 0.0:
            U[1] += p_ref
            U[2] += q_ref
            U[3] += r_ref
        elif mode == 2:
            U[1] += phi_ref + cc[C_LAG] * phi_rate
            U[2] += theta_ref + cc[C_LAG] * theta_rate
        elif mode == 0 and cc[C_KW] != 0.0 and cc[C_FF] != 0.0:
            U[1] += cc[C_KW] * p_ref
            U[2] += cc[C_KW] * q_ref
            U[3] += cc[C_KW] * r_ref
        finite = True
        for a in range(nu_k):
            finite = finite and math.isfinite(U[a])
        if not finite:
            U[0], U[1], U[2], U[3] = cc[C_M] * cc[C_G], 0.0, 0.0, 0.0
        # _limit_and_encode: the setpoint (sp0..sp4) and whether it saturated
        t_req = U[0]
        t = min(max(t_req, cc[C_TMIN]), cc[C_TMAX])
        thrust_sat = t != t_req
        sp1 = sp2 = sp3 = sp4 = 0.0
        if mode == 0:
            W[0], W[1], W[2], W[3] = t, U[1], U[2], U[3]
            _mix(P, cc[C_UMAX_MIX], t_dir, t, U[1], U[2], U[3], rot, s1, s2, s3, s4)
            for a in range(4):
                acc = 0.0
                for b in range(nr):
                    acc += G[a, b] * rot[b]
                ach[a] = acc
            tol = SAT_TOL * max(1.0, cc[C_MAXCOLL])
            thrust_sat = thrust_sat or abs(ach[0] - t) > tol
            att_sat = False
            for a in range(1, 4):
                att_sat = att_sat or abs(ach[a] - W[a]) > SAT_TOL * mt[a - 1] + 1e-15
            sp0 = ach[0] / cc[C_MAXCOLL]
            sp1, sp2, sp3 = ach[1] / mt[0], ach[2] / mt[1], ach[3] / mt[2]
        elif mode == 1:
            lim = cc[C_MAXRATE]
            sp1 = min(max(U[1], -lim), lim)
            sp2 = min(max(U[2], -lim), lim)
            sp3 = min(max(U[3], -lim), lim)
            att_sat = sp1 != U[1] or sp2 != U[2] or sp3 != U[3]
            sp0 = t * cc[C_TPN]
        else:
            lim = cc[C_TILT]
            ph = min(max(U[1], -lim), lim)
            th = min(max(U[2], -lim), lim)
            att_sat = ph != U[1] or th != U[2]
            if psi - yaw_ref != 0.0:      # retilt
                cph, sph = math.cos(ph), math.sin(ph)
                bx, by, bz = cph * math.sin(th), -sph, cph * math.cos(th)
                bx, by = cd * bx - sd * by, sd * bx + cd * by
                ph, th = math.atan2(-by, math.sqrt(bx * bx + bz * bz)), math.atan2(bx, bz)
            cf2, sf2 = math.cos(ph / 2), math.sin(ph / 2)
            ct2, st2 = math.cos(th / 2), math.sin(th / 2)
            cp2, sp2_ = cyr2, syr2
            sp1 = cf2 * ct2 * cp2 + sf2 * st2 * sp2_
            sp2 = sf2 * ct2 * cp2 - cf2 * st2 * sp2_
            sp3 = cf2 * st2 * cp2 + sf2 * ct2 * sp2_
            sp4 = cf2 * ct2 * sp2_ - sf2 * st2 * cp2
            sp0 = t * cc[C_TPN]
        sat = thrust_sat or att_sat
        if has_i and dt > 0.0 and not sat:
            integ[0, i] = min(max(integ[0, i] + dxn * dt, -bounds[0]), bounds[0])
            integ[1, i] = min(max(integ[1, i] + dyn * dt, -bounds[1]), bounds[1])
            integ[2, i] = min(max(integ[2, i] + ez * dt, -bounds[2]), bounds[2])
            integ[3, i] = min(max(integ[3, i] + e_psi * dt, -bounds[3]), bounds[3])
        # --- the flight stack (BatchFlightStack.rotor_commands), on the estimate ---
        T = min(max(sp0, 0.0), 1.0) * fc[F_MAXCOLL]
        if mode == 0:
            mx_ = min(max(sp1, -1.0), 1.0) * fc[F_MX]
            my_ = min(max(sp2, -1.0), 1.0) * fc[F_MY]
            mz_ = min(max(sp3, -1.0), 1.0) * fc[F_MZ]
        else:
            if mode == 1:
                wp, wq, wr = sp1, sp2, sp3
            else:
                nq = math.sqrt(sp1 * sp1 + sp2 * sp2 + sp3 * sp3 + sp4 * sp4)
                bw, bx, by, bz = sp1 / nq, sp2 / nq, sp3 / nq, sp4 / nq
                aw, ax, ay, az = qw, -qx, -qy, -qz
                e0 = aw * bw - ax * bx - ay * by - az * bz
                e1 = aw * bx + ax * bw + ay * bz - az * by
                e2 = aw * by - ax * bz + ay * bw + az * bx
                e3 = aw * bz + ax * by - ay * bx + az * bw
                sg = 2.0 if e0 >= 0.0 else -2.0
                lim = fc[F_MAXRATE]
                wp = min(max(sg * fc[F_KATT] * e1 + 0.0, -lim), lim)
                wq = min(max(sg * fc[F_KATT] * e2 + 0.0, -lim), lim)
                wr = min(max(sg * fc[F_KATTYAW] * e3 + 0.0, -lim), lim)
            ep, eq, er = wp - p, wq - q, wr - r
            ilim = fc[F_ILIM]
            irate[0, i] = min(max(irate[0, i] + fc[F_KIRATE] * ep * dt, -ilim), ilim)
            irate[1, i] = min(max(irate[1, i] + fc[F_KIRATE] * eq * dt, -ilim), ilim)
            irate[2, i] = min(max(irate[2, i] + fc[F_KIRATE] * er * dt, -ilim), ilim)
            fix, fiy, fiz = fc[F_IX], fc[F_IY], fc[F_IZ]
            mx_ = fix * (fc[F_KRATE] * ep + irate[0, i])
            my_ = fiy * (fc[F_KRATE] * eq + irate[1, i])
            mz_ = fiz * (fc[F_KRATE] * er + irate[2, i])
            mx_ += q * r * (fiz - fiy)
            my_ += r * p * (fix - fiz)
            mz_ += p * q * (fiy - fix)
        _mix(P, cc[C_UMAX_MIX], t_dir, T, mx_, my_, mz_, rot, s1, s2, s3, s4)
        umax = fc[F_UMAX_PLANT]
        for j in range(nr):     # Plant.set_rotor_commands
            u = rot[j]
            cmd[j, i] = min(u, umax) if u > 0.0 else 0.0
        # --- the plant: spt steps, the gusts redrawn where the numpy path redraws them ---
        st_ = 0
        for ui in range(nu + 1):
            stop = gust_at[ui] if ui < nu else spt
            if stop > st_:
                _rk4_trial(x, rotors, cmd, gust, i, h, m_inv, g, ix, iy, iz, cx, cy, cz, kl, kq, kr, fx0,
                           fy0, fz0, nx, ny, nz, A, alpha, wind, stop - st_)
                st_ = stop
            if ui < nu:
                for a in range(3):
                    gust[a, i] = gust_a[i] * gust[a, i] + gust_b[i] * gust_rand[ui, a, jj]
        # --- envelope, failure and metrics (BatchClosedLoop.run) ---
        pn, pe, pd = x[0, i], x[1, i], x[2, i]
        vn, ve, vd = x[3, i], x[4, i], x[5, i]
        qx, qy = x[7, i], x[8, i]
        # The tilt's cosine: the largest tilt is kept as the smallest cosine (acos is monotone).
        ctilt = min(max(1.0 - 2.0 * (qx * qx + qy * qy), -1.0), 1.0)
        speed = math.sqrt(vn * vn + ve * ve + vd * vd)
        alt = -pd
        cd_ = bs.OK
        if not (env[4] <= pn and pn <= env[5] and env[6] <= pe and pe <= env[7]):
            cd_ = bs.GEOFENCE
        if alt > env[3] or alt < env[2]:
            cd_ = bs.ALTITUDE
        if speed > env[1]:
            cd_ = bs.SPEED
        if ctilt < cos_guard and math.acos(ctilt) * (180.0 / math.pi) > env[0]:
            cd_ = bs.TILT
        if pd >= 0.0:
            cd_ = bs.CRASH
        allfin = finite
        for a in range(13):
            allfin = allfin and math.isfinite(x[a, i])
        if not allfin:
            cd_ = bs.NONFINITE
        code[i] = cd_
        ok = cd_ == bs.OK
        dn, de, dd = pn - rn1, pe - re1, pd - rd1
        err = math.sqrt(dn * dn + de * de + dd * dd)
        if ok:
            met[M_SUMSQ, i] += err * err
            met[M_COUNT, i] += 1.0
            met[M_MAXERR, i] = max(met[M_MAXERR, i], err)
            met[M_FINAL, i] = err
            met[M_TILT, i] = min(met[M_TILT, i], ctilt)
            met[M_SPEED, i] = max(met[M_SPEED, i], speed)
        else:
            failed += 1
        if sat and ok:
            met[M_SATTICKS, i] += 1.0
            met[M_RUN, i] += 1.0
            met[M_LONGEST, i] = max(met[M_LONGEST, i], met[M_RUN, i])
        else:
            met[M_RUN, i] = 0.0
        sl = rec_slot[i]
        if sl >= 0:
            for a in range(13):
                trace[k + 1, a, sl] = x[a, i]
        hrow = (k + 1) % H
        for a in range(13):
            hist[hrow, a, i] = x[a, i]
    return failed


def kernel():
    """_tick compiled (the mixer, interval and plant helpers inlined), once per process; numba's
    cache keeps the machine code between processes."""
    global _compiled, _mix, _shift_interval, _rk4_trial
    if _compiled is None:
        import numba

        bs._numba_kernel()          # compiles bs._rk4_trial, inlined into _tick
        _rk4_trial = bs._rk4_trial
        opts = dict(cache=True, fastmath=False, error_model="numpy")
        _shift_interval = numba.njit(inline="always", **opts)(_shift_interval)
        _mix = numba.njit(inline="always", **opts)(_mix)
        _compiled = numba.njit(**opts)(_tick)
    return _compiled


def constants(loop: "bs.BatchClosedLoop", bc: "bs.BatchController", fs: "bs.BatchFlightStack"):
    """The kernel's constants, read from the objects the numpy path reads them from."""
    ctl = bc.ctl
    cc = np.zeros(C_N)
    cc[C_MODE] = MODE_CODES[ctl.mode]
    cc[C_HAS_I] = bc.has_integral
    cc[C_EXMAX], cc[C_EYMAX] = bc.ex_max, bc.ey_max
    cc[C_FF] = ctl.feedforward
    cc[C_KV], cc[C_M], cc[C_G] = ctl.kv_m, ctl.m, ctl.g
    cc[C_TILT], cc[C_LAG], cc[C_KW] = ctl.max_tilt_rad, ctl.attitude_lag_s, ctl.kw
    cc[C_TMIN], cc[C_TMAX], cc[C_MAXCOLL] = ctl.t_min_n, ctl.t_max_n, ctl.max_collective_n
    cc[C_TPN], cc[C_MAXRATE] = ctl.thrust_per_n, ctl.max_rate_rad_s
    cc[C_UMAX_MIX] = bc.mixer.u_max
    cc[C_VTAU], cc[C_JUMP] = bc.vel_tau_s, bc.jump_m
    cc[C_RATES_FF] = bc.rates_ff
    gn = fs.gains
    fc = np.zeros(F_N)
    fc[F_KATT], fc[F_KATTYAW], fc[F_KRATE], fc[F_KIRATE] = gn.k_att, gn.k_att_yaw, gn.k_rate, gn.ki_rate
    fc[F_ILIM] = RATE_INTEGRAL_LIMIT
    fc[F_IX], fc[F_IY], fc[F_IZ] = fs.inertia
    fc[F_MAXCOLL] = fs.max_collective_n
    fc[F_MX], fc[F_MY], fc[F_MZ] = fs.max_torque
    fc[F_MAXRATE] = fs.max_rate
    fc[F_UMAX_PLANT] = loop.u_max
    e = loop.envelope
    env = np.array([e.max_tilt_deg, e.max_speed_m_s, *e.altitude_band_m, *e.geofence_north_m, *e.geofence_east_m],
                   dtype=float)
    return dict(cc=cc, K=np.ascontiguousarray(bc.K, dtype=float), idx=np.asarray(bc.idx, dtype=np.int64),
                bounds=np.ascontiguousarray(bc.bounds), P=np.ascontiguousarray(bc.mixer.P),
                t_dir=np.ascontiguousarray(bc.mixer.t_dir), G=np.ascontiguousarray(bc.G), mt=np.ascontiguousarray(bc.mt),
                fc=fc, env=env)


def run(loop: "bs.BatchClosedLoop", ref: "bs.RefTable", rng: np.random.Generator, record=()) -> "bs.BatchResult":
    """BatchClosedLoop.run on the fused kernel: the same result, the same draws from ``rng``."""
    tick = kernel()
    n, K = loop.n, len(ref.t_s) - 1
    bc = bs.BatchController(loop.ctl, n)
    fs = bs.BatchFlightStack(loop.ctl, n, loop.control_dt_s)
    if not bc.mixer.closed_form:
        raise ValueError("the fused kernel needs a mixer whose rotors all lift (use backend 'numba' or 'numpy')")
    kc = constants(loop, bc, fs)
    c, tp = loop.consts, loop.params
    spt, gs, h, dt = loop.steps_per_tick, loop.gust_steps, loop.physics_dt_s, loop.control_dt_s
    x = loop.initial_state(ref)
    rotors = loop.hover_rotors()
    cmd = rotors.copy()
    gust = np.zeros((3, n))
    hist = np.empty((int(loop.lag.max()) + 1, bs.N_BODY, n))
    hist[0] = x
    lag = np.ascontiguousarray(loop.lag, dtype=np.int64)
    noisy = np.ascontiguousarray(loop._noisy)
    nstd = np.ascontiguousarray(np.stack([tp.position_noise_m, tp.velocity_noise_m_s, tp.attitude_noise_rad,
                                          tp.rate_noise_rad_s]))
    met = np.zeros((M_N, n))
    met[M_TILT] = 1.0               # the cosine of the largest tilt (level)
    state = dict(integ=np.zeros((4, n)), cbias=np.zeros((3, n)), roff=np.zeros((3, n)), last=np.zeros((6, n)),
                 irate=np.zeros((3, n)), met=met, code=np.zeros(n, dtype=np.int64))
    refs = np.ascontiguousarray(np.vstack([ref.position_ned_m, ref.velocity_ned_m_s, ref.accel_ned_m_s2,
                                           ref.jerk_ned_m_s3, ref.yaw_rad, ref.yaw_rate_rad_s]))
    record = np.asarray(record, dtype=int)
    rec_slot = np.full(n, -1, dtype=np.int64)
    rec_slot[record] = np.arange(len(record))
    trace = np.empty((K + 1, bs.N_BODY, len(record)))
    trace[0] = x[:, record]
    failure = np.zeros(n, dtype=int)
    failure_t = np.full(n, np.nan)
    act = np.arange(n, dtype=np.int64)
    no_noise = np.empty((12, 0))
    no_gust = np.empty((0, 3, 0))
    gust_pattern: dict[int, np.ndarray] = {}
    gusty_all = c.gust_b > 0.0
    any_noisy, gusty = bool(noisy.any()), bool(gusty_all.any())
    dead_slots = np.empty(0, dtype=int)
    flown = -1                                # the last tick flown
    for k in range(K):
        if not len(act):
            break
        # The draws of the numpy path, in its order: this tick's estimate, then its gust updates.
        noise = rng.standard_normal((12, len(act))) if any_noisy else no_noise
        first = (-k * spt) % gs
        at = gust_pattern.get(first)
        if at is None:
            at = gust_pattern[first] = np.arange(first, spt, gs, dtype=np.int64)
        if gusty and len(at):
            gr = np.stack([rng.standard_normal((3, len(act))) for _ in range(len(at))])
        else:
            at, gr = at[:0], no_gust
        nfail = tick(k, spt, h, dt, act, noise, at, gr, refs, kc["cc"], kc["K"], kc["idx"], kc["bounds"],
                     kc["P"], kc["t_dir"], kc["G"], kc["mt"], kc["fc"], kc["env"],
                     c.m_inv, c.g, c.ix, c.iy, c.iz, c.cx, c.cy, c.cz, c.kl, c.kq, c.kr, c.fx0, c.fy0, c.fz0,
                     c.nx, c.ny, c.nz, c.alloc_scaled, c.motor_alpha, c.gust_a, c.gust_b, c.wind, x, rotors, cmd,
                     gust, hist, lag, noisy, nstd, loop._bias, state["integ"], state["cbias"], state["roff"],
                     state["last"], state["irate"], state["met"], state["code"], rec_slot, trace)
        flown = k
        if len(dead_slots):
            trace[k + 1, :, dead_slots] = trace[k, :, dead_slots]
        if nfail:
            codes = state["code"][act]
            bad = codes != bs.OK
            dead = act[bad]
            failure[dead] = codes[bad]
            failure_t[dead] = ref.t_s[k + 1]
            act = act[~bad]
            any_noisy, gusty = bool(noisy[act].any()), bool(gusty_all[act].any())
            if len(record):
                dead_slots = np.nonzero(failure[record] != bs.OK)[0]
    if len(dead_slots) and flown + 2 <= K:   # every trial died: the trace holds their last states
        trace[flown + 2:][:, :, dead_slots] = trace[flown + 1][:, dead_slots]
    met = state["met"]
    count = met[M_COUNT]
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(met[M_SUMSQ] / np.maximum(count, 1))
    return bs.BatchResult(rms_error_m=rms, max_error_m=met[M_MAXERR].copy(), final_error_m=met[M_FINAL].copy(),
                          max_tilt_deg=np.degrees(np.arccos(met[M_TILT])), max_speed_m_s=met[M_SPEED].copy(),
                          saturated_fraction=met[M_SATTICKS] / max(K, 1),
                          longest_saturation_s=met[M_LONGEST] * loop.control_dt_s, failure=failure,
                          failure_time_s=failure_t, vehicle_steps=int(count.sum()) * spt,
                          trace=trace if len(record) else None,
                          trace_ref=ref.position_ned_m.copy() if len(record) else None)
