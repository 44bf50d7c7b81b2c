"""The numba ray caster of the pipe world: first wall or water hit of each ray, with its chainage,
angle and incidence cosine. The geometry it marches through (segment, defect, ovality and water
tables: see :mod:`pipeodo.services.sim.pipe_geometry`) is evaluated by the kernels there; numba
inlines them here (a change there purges this package's numba cache: see
:mod:`pipeodo.services.sim`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pipeodo.services.sim.pipe_geometry import frame_at, nearest, nominal_radius, radius_at, radius_nom_ov, water_depth


@njit(cache=True)
def _eval(seg, ov, dfx, wat, wramp, qx, qy, qz, fr):
    """At point q: (s, k, rho, phi, f_wall, f_water); frame in fr (f_water 1e9 if dry)."""
    s, k = nearest(seg, qx, qy, qz)
    frame_at(seg, k, s, fr)
    wx = qx - fr[0]
    wy = qy - fr[1]
    wz = qz - fr[2]
    y = wx * fr[4] + wy * fr[7] + wz * fr[10]
    z = wx * fr[5] + wy * fr[8] + wz * fr[11]
    rho = math.sqrt(y * y + z * z)
    phi = math.atan2(z, y)
    rw = radius_at(seg, k, s, phi, ov, dfx)
    fw = 1e9
    if wat.shape[0] > 0:
        dep = water_depth(s, wat, wramp)
        if dep > 0.0:
            gy = -fr[10]
            gz = -fr[11]
            gn = math.sqrt(gy * gy + gz * gz)
            if gn > 1e-6:
                gy /= gn
                gz /= gn
                phid = math.atan2(gz, gy)
                level = radius_at(seg, k, s, phid, ov, dfx) - dep
                fw = level - (y * gy + z * gz)
    return s, k, rho, phi, rw - rho, fw


@njit(cache=True)
def _g(seg, ov, dfx, wat, wramp, ox, oy, oz, dx, dy, dz, t, use_water, fr):
    s, k, rho, phi, f1, f2 = _eval(seg, ov, dfx, wat, wramp, ox + t * dx, oy + t * dy, oz + t * dz, fr)
    if use_water and f2 < f1:
        return f2
    return f1


@njit(cache=True)
def _torus_hit(seg, k, r0, arc_lo, arc_hi, kappa, ox, oy, oz, dx, dy, dz, t0):
    """Exit of the ray o + t d (t > t0) through the tube of radius r0 around the arc of segment
    k, found by sphere tracing on the exact distance to the torus and polished by Newton; -1 if
    the ray leaves the chainage range [arc_lo, arc_hi] of the arc first (steps stay inside it:
    kappa bounds how far the nearest-centreline chainage moves per unit step)."""
    Cx, Cy, Cz = seg[k, 24], seg[k, 25], seg[k, 26]
    bx, by, bz = seg[k, 30], seg[k, 31], seg[k, 32]
    ux, uy, uz = -seg[k, 27], -seg[k, 28], -seg[k, 29]  # from the centre C toward the arc start
    ex, ey, ez = seg[k, 9], seg[k, 12], seg[k, 15]  # tangent at the start
    rb = seg[k, 3]
    s0 = seg[k, 0]
    db = dx * bx + dy * by + dz * bz
    t = t0
    for _ in range(100):
        qx = ox + t * dx - Cx
        qy = oy + t * dy - Cy
        qz = oz + t * dz - Cz
        hb = qx * bx + qy * by + qz * bz
        px = qx - hb * bx
        py = qy - hb * by
        pz = qz - hb * bz
        rp = math.sqrt(px * px + py * py + pz * pz)
        dd = math.sqrt((rp - rb) * (rp - rb) + hb * hb)
        f = r0 - dd
        sq = s0 + rb * math.atan2(px * ex + py * ey + pz * ez, px * ux + py * uy + pz * uz)
        room = min(sq - arc_lo, arc_hi - sq)
        if room <= 1e-6:
            return -1.0
        if f < 1e-4:
            # Newton on f(t) = r0 - distance to the bend circle (f decreases through the wall)
            for _n in range(8):
                dpr = (px * dx + py * dy + pz * dz) / rp
                df = -((rp - rb) * dpr + hb * db) / dd
                if df > -1e-6:
                    return -1.0
                step = f / df
                if abs(step) > 1e-3:
                    return -1.0
                t -= step
                qx = ox + t * dx - Cx
                qy = oy + t * dy - Cy
                qz = oz + t * dz - Cz
                hb = qx * bx + qy * by + qz * bz
                px = qx - hb * bx
                py = qy - hb * by
                pz = qz - hb * bz
                rp = math.sqrt(px * px + py * py + pz * pz)
                dd = math.sqrt((rp - rb) * (rp - rb) + hb * hb)
                f = r0 - dd
                if abs(f) < 1e-12:
                    break
            sq = s0 + rb * math.atan2(px * ex + py * ey + pz * ez, px * ux + py * uy + pz * uz)
            if abs(f) < 1e-10 and sq > arc_lo and sq < arc_hi:
                return t
            return -1.0
        t += min(f, kappa * room)
    return -1.0


# long kernel: one pass per ray whose march, bracket refinement and normal share ~30 per-ray scalars in registers
@njit(cache=True)
def cast_rays(O, D, seg, ov, dfx, wat, wramp, zone_s, zone_cap, zone_drin, zone_prism, kappa, length, t_max,
              out_t, out_s, out_phi, out_surf, out_cos, out_iter):
    """Cast rays O + t D (D unit, shape (N, 3)); first wall (1) or water (2) hit, 0 miss.

    March: from each point, jump to where the ray meets the local cylinder of the wall
    radius (exact on a straight pipe), capped at zone boundaries (segment ends, defect
    zones) and to 0.15 r on bends; inside defect zones first jump to a cylinder that lies
    below every defect, then step at most the zone's cap. When the wall (or water)
    function changes sign, an Illinois regula falsi refines the hit to < 1e-7 m in t.

    Prismatic zones (``zone_prism`` finite, see PipeWorld: the wall there is r0 (1 + A cos
    2(phi - theta)), nothing else): on a straight the hit is solved in the cross-section (the
    cylinder jump, then Newton on r(phi) - rho, exact for A = 0) and confirmed by one
    evaluation; in a round bend (A = 0) the exit through its torus is found directly
    (:func:`_torus_hit`); otherwise on a bend the step is at least the distance to the wall r0 (1 - |A|) - rho
    (sphere tracing: the wall keeps that distance from the centreline) while the sphere stays
    inside the prismatic run (kappa = min (rb - r) / rb bounds the chainage a step can move);
    the hit's normal is analytic (no finite differences).
    """
    fr = np.empty(12)
    fr_o = np.empty(12)
    s_o, k_o, rho_o, phi_o, f1_o, f2_o = 0.0, 0, 0.0, 0.0, 0.0, 0.0
    nz = zone_s.shape[0]
    for i in range(O.shape[0]):
        ox, oy, oz = O[i, 0], O[i, 1], O[i, 2]
        dx, dy, dz = D[i, 0], D[i, 1], D[i, 2]
        out_surf[i] = 0
        out_t[i] = np.inf
        out_s[i] = np.nan
        out_phi[i] = np.nan
        out_cos[i] = 0.0
        if i > 0 and ox == O[i - 1, 0] and oy == O[i - 1, 1] and oz == O[i - 1, 2]:
            s, k, rho, phi, f1, f2 = s_o, k_o, rho_o, phi_o, f1_o, f2_o
            for j in range(12):
                fr[j] = fr_o[j]
        else:
            s, k, rho, phi, f1, f2 = _eval(seg, ov, dfx, wat, wramp, ox, oy, oz, fr)
            s_o, k_o, rho_o, phi_o, f1_o, f2_o = s, k, rho, phi, f1, f2
            for j in range(12):
                fr_o[j] = fr[j]
        use_water = f2 > 0.0
        g = min(f1, f2) if use_water else f1
        if g <= 0.0 or s < 0.0 or s > length:
            continue
        t = 0.0
        t_prev = 0.0
        g_prev = g
        found = False
        n_march = 0
        for _it in range(500):
            n_march += 1
            # local cylinder jump
            tx, ty, tz = fr[3], fr[6], fr[9]
            wx = ox + t * dx - fr[0]
            wy = oy + t * dy - fr[1]
            wz = oz + t * dz - fr[2]
            wt = wx * tx + wy * ty + wz * tz
            dt_ax = dx * tx + dy * ty + dz * tz
            wx -= wt * tx
            wy -= wt * ty
            wz -= wt * tz
            px = dx - dt_ax * tx
            py = dy - dt_ax * ty
            pz = dz - dt_ax * tz
            a = px * px + py * py + pz * pz
            b = 2.0 * (wx * px + wy * py + wz * pz)
            z = np.searchsorted(zone_s, s, side="right") - 1
            if z < 0:
                z = 0
            if z > nz - 2:
                z = nz - 2
            drin = zone_drin[z]
            cap = max(zone_cap[z], 1e-4)
            r_here = rho + f1
            r_target = r_here
            in_shell = False
            close = False
            if drin > 0.0:
                r_target = radius_nom_ov(seg, k, s, phi, ov) - drin
                if rho >= r_target:
                    in_shell = True
            if in_shell:
                rate = (wx * px + wy * py + wz * pz) / max(rho, 1e-9)
                tau = f1 / max(rate, 0.05)
                tau = min(tau, cap)
            else:
                cc = rho * rho - r_target * r_target
                if a < 1e-14:
                    tau = 1e9
                else:
                    disc = b * b - 4.0 * a * cc
                    tau = (-b + math.sqrt(max(disc, 0.0))) / (2.0 * a)
                # land just short of the cylinder; once close, step exactly onto it (Newton-like:
                # exact for a locally cylindrical wall, accepted when |g| < 1e-9 below)
                close = tau <= 1e-4
                if not close:
                    tau = tau - 2e-5
            prism = zone_prism[z, 0] == zone_prism[z, 0]  # not nan
            exact = False
            if prism and seg[k, 2] == 0.0 and not close and a >= 1e-14:
                # straight prismatic wall: solve r0 (1 + A cos 2(phi - theta)) = rho in the cross-section
                A = zone_prism[z, 2]
                r0 = nominal_radius(seg, k, s)
                e1x, e1y, e1z = fr[4], fr[7], fr[10]
                e2x, e2y, e2z = fr[5], fr[8], fr[11]
                cy = wx * e1x + wy * e1y + wz * e1z
                cz = wx * e2x + wy * e2y + wz * e2z
                qy = px * e1x + py * e1y + pz * e1z
                qz = px * e2x + py * e2y + pz * e2z
                tn = tau + 2e-5
                if A != 0.0:
                    for _nw in range(12):
                        yy = cy + tn * qy
                        zz = cz + tn * qz
                        rr2 = yy * yy + zz * zz
                        rr = math.sqrt(rr2)
                        ph = math.atan2(zz, yy)
                        c2 = 2.0 * (ph - ov[1])
                        h = r0 * (1.0 + A * math.cos(c2)) - rr
                        dh = -2.0 * r0 * A * math.sin(c2) * (yy * qz - zz * qy) / rr2 - (yy * qy + zz * qz) / rr
                        if dh > -1e-9:
                            break
                        step = h / dh
                        tn -= step
                        if abs(step) < 1e-12:
                            break
                if tn > 0.0:
                    tau = tn
                    exact = True
            t_torus = -1.0
            if prism and seg[k, 2] != 0.0 and zone_prism[z, 2] == 0.0 and not close:
                t_torus = _torus_hit(seg, k, nominal_radius(seg, k, s), max(zone_prism[z, 0], seg[k, 0]),
                                     min(zone_prism[z, 1], seg[k, 0] + seg[k, 1]), kappa, ox, oy, oz, dx, dy, dz, t)
            if t_torus > t:
                tau = t_torus - t  # on the bend's torus: confirmed by the evaluation below
                exact = True
            else:
                tau_free = tau
                if seg[k, 2] != 0.0:
                    tau = min(tau, 0.15 * r_here)
                    if prism:
                        r_min = nominal_radius(seg, k, s) * (1.0 - abs(zone_prism[z, 2]))
                        sph = min(r_min - rho, kappa * min(zone_prism[z, 1] - s, s - zone_prism[z, 0])) - 2e-5
                        tau = max(tau, sph)
                if dt_ax > 1e-9:
                    tau = min(tau, (zone_s[z + 1] - s) / dt_ax + 1e-5)
                elif dt_ax < -1e-9:
                    tau = min(tau, (zone_s[z] - s) / dt_ax + 1e-5)
                if tau < tau_free:
                    exact = False
            close = close or exact
            tau = max(tau, 1e-9 if close else 1e-6)
            t_new = t + tau
            if t_new > t_max:
                break
            s, k, rho, phi, f1, f2 = _eval(
                seg, ov, dfx, wat, wramp, ox + t_new * dx, oy + t_new * dy, oz + t_new * dz, fr
            )
            g = min(f1, f2) if use_water else f1
            if close and abs(g) < 1e-9:
                t_prev = t_new  # on the wall: a zero-width bracket
                g_prev = g
                t = t_new
                found = True
                break
            if g <= 0.0:
                t_prev = t
                t = t_new
                found = True
                break
            if s < 0.0 or s > length:
                break
            t_prev = t
            g_prev = g
            t = t_new
        if not found:
            continue
        # Illinois regula falsi on [t_prev (g > 0), t (g <= 0)]
        ta = t_prev
        ga = g_prev
        tb = t
        gb = g
        side = 0
        n_ref = 0
        fresh = True  # s, k, rho, phi, f1, f2 and fr still hold the evaluation at t
        for _it in range(60):
            n_ref += 1
            if tb - ta < 1e-7:
                break
            fresh = False
            tm = tb - gb * (tb - ta) / (gb - ga)
            if not (tm > ta and tm < tb):
                tm = 0.5 * (ta + tb)
            gm = _g(seg, ov, dfx, wat, wramp, ox, oy, oz, dx, dy, dz, tm, use_water, fr)
            if abs(gm) < 1e-10:
                ta = tm
                tb = tm
                ga = gm
                gb = gm
                break
            if gm > 0.0:
                ta = tm
                ga = gm
                if side == 1:
                    gb *= 0.5
                side = 1
            else:
                tb = tm
                gb = gm
                if side == -1:
                    ga *= 0.5
                side = -1
        th = ta if abs(ga) < abs(gb) else tb
        if not (fresh and th == t):
            s, k, rho, phi, f1, f2 = _eval(seg, ov, dfx, wat, wramp, ox + th * dx, oy + th * dy, oz + th * dz, fr)
        surf = 2 if (use_water and f2 < f1) else 1
        # inward surface normal. wall: grad(r(s, phi) - rho) = dr/ds t + dr/dphi e_phi / rho - e_rho
        # (r's derivatives by central differences; chainage gradient taken as the tangent);
        # water: the upward direction in the cross-section.
        cph = math.cos(phi)
        sph = math.sin(phi)
        erx = cph * fr[4] + sph * fr[5]
        ery = cph * fr[7] + sph * fr[8]
        erz = cph * fr[10] + sph * fr[11]
        if surf == 2:
            gy = -fr[10]
            gz = -fr[11]
            gn = math.sqrt(gy * gy + gz * gz)
            gr0 = -(gy * fr[4] + gz * fr[5]) / gn
            gr1 = -(gy * fr[7] + gz * fr[8]) / gn
            gr2 = -(gy * fr[10] + gz * fr[11]) / gn
        else:
            z = np.searchsorted(zone_s, s, side="right") - 1
            z = min(max(z, 0), nz - 2)
            if zone_prism[z, 0] == zone_prism[z, 0] and s - 1e-4 > zone_s[z] and s + 1e-4 < zone_s[z + 1]:
                drs = 0.0  # prismatic: r = r0 (1 + A cos 2(phi - theta)) with r0, A constant
                drp = -2.0 * nominal_radius(seg, k, s) * zone_prism[z, 2] * math.sin(2.0 * (phi - ov[1]))
            else:
                hs = 1e-4
                hp = 1e-3
                drs = (radius_at(seg, k, s + hs, phi, ov, dfx) - radius_at(seg, k, s - hs, phi, ov, dfx)) / (2 * hs)
                drp = (radius_at(seg, k, s, phi + hp, ov, dfx) - radius_at(seg, k, s, phi - hp, ov, dfx)) / (2 * hp)
            epx = -sph * fr[4] + cph * fr[5]
            epy = -sph * fr[7] + cph * fr[8]
            epz = -sph * fr[10] + cph * fr[11]
            q = drp / max(rho, 1e-9)
            gr0 = drs * fr[3] + q * epx - erx
            gr1 = drs * fr[6] + q * epy - ery
            gr2 = drs * fr[9] + q * epz - erz
        gn = math.sqrt(gr0 * gr0 + gr1 * gr1 + gr2 * gr2)
        cosi = 0.0
        if gn > 0.0:
            # the inward normal is +grad: the reversed ray meets it at cos = -d . n
            cosi = -(dx * gr0 + dy * gr1 + dz * gr2) / gn
        out_t[i] = th
        out_s[i] = s
        out_phi[i] = phi
        out_surf[i] = surf
        out_cos[i] = max(cosi, 0.0)
        out_iter[i] = n_march * 1000 + n_ref

