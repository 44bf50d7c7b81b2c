"""Numba kernels of the pipe geometry: centreline frame, nearest centreline point, wall radius,
water depth, and the vectorised queries :class:`~pipeodo.services.sim.world.PipeWorld` calls.
:mod:`pipeodo.services.sim.world` packs the scenario into the flat arrays used here; nothing in this
module knows about pydantic or the scenario format. The ray caster built on these is
:mod:`pipeodo.services.sim.raycast`.

Segment table ``seg`` (n, SEG_W), one row per segment, in metres and radians:
  0 s0, 1 length, 2 kind (0 straight/reducer, 1 circular arc), 3 bend radius, 4 d_in,
  5 d_out, 6:9 p0_W, 9:18 R0_WP (row-major), 18:21 n_P (bend direction in the start
  frame), 21:24 b_P (bend axis in the start frame), 24:27 arc centre C_W, 27:30 n_W, 30:33 b_W.
The pipe frame R_WP(s) is rotation-minimising: column 0 the tangent; on an arc the whole
frame turns about the bend axis b, on straights it is constant.

Wall radius r(s, phi): phi is the angle about the tangent from column 1 toward column 2.
Defect table ``dfx`` (m, DEF_W), column 0 the kind:
  0 dislocation: 1 at, 2 length, 3 half diameter step, 4 axis offset, 5 offset angle, 6 edge
  1 bump/dent:   1 centre s, 2 half length, 3 inward height, 4 centre angle, 5 half width (rad)
  2 circ. crack: 1 s, 2 half width (m), 3 depth, 4 lip height, 5 centre angle, 6 half extent (rad)
  3 long. crack: 1 s start, 2 length, 3 depth, 4 lip height, 5 angle, 6 half width (m),
                 7 nominal radius (for the texture's arc distance)
Ovality ``ov`` = (a, major-axis angle, s_start, s_end): r *= 1 + a cos 2(phi - angle).
Water ``wat`` (k, 3) = (s_start, s_end, depth at the invert), ramped over ``wramp``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SEG_W = 33
DEF_W = 8
_TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def seg_index(seg, s):
    k = 0
    n = seg.shape[0]
    while k < n - 1 and s >= seg[k + 1, 0]:
        k += 1
    return k


@njit(cache=True, inline="always")
def frame_at(seg, k, s, out):
    """Centre c_W -> out[0:3], R_WP row-major -> out[3:12] at chainage s in segment k."""
    u = s - seg[k, 0]
    if seg[k, 2] == 0.0:
        for i in range(3):
            out[i] = seg[k, 6 + i] + u * seg[k, 9 + 3 * i]
        for i in range(9):
            out[3 + i] = seg[k, 9 + i]
        return
    rb = seg[k, 3]
    th = u / rb
    ct = math.cos(th)
    st = math.sin(th)
    # local offset in the start frame: rb (sin th e0 + (1 - cos th) n_P)
    l0 = rb * st
    l1 = rb * (1.0 - ct) * seg[k, 19]
    l2 = rb * (1.0 - ct) * seg[k, 20]
    for i in range(3):
        out[i] = seg[k, 6 + i] + seg[k, 9 + 3 * i] * l0 + seg[k, 10 + 3 * i] * l1 + seg[k, 11 + 3 * i] * l2
    # Rot(b_P, th) by Rodrigues, then R = R0 @ Rot
    b0 = seg[k, 21]
    b1 = seg[k, 22]
    b2 = seg[k, 23]
    oc = 1.0 - ct
    m00 = ct + oc * b0 * b0
    m01 = oc * b0 * b1 - st * b2
    m02 = oc * b0 * b2 + st * b1
    m10 = oc * b1 * b0 + st * b2
    m11 = ct + oc * b1 * b1
    m12 = oc * b1 * b2 - st * b0
    m20 = oc * b2 * b0 - st * b1
    m21 = oc * b2 * b1 + st * b0
    m22 = ct + oc * b2 * b2
    for i in range(3):
        a0 = seg[k, 9 + 3 * i]
        a1 = seg[k, 10 + 3 * i]
        a2 = seg[k, 11 + 3 * i]
        out[3 + 3 * i] = a0 * m00 + a1 * m10 + a2 * m20
        out[4 + 3 * i] = a0 * m01 + a1 * m11 + a2 * m21
        out[5 + 3 * i] = a0 * m02 + a1 * m12 + a2 * m22


@njit(cache=True, inline="always")
def nearest(seg, qx, qy, qz):
    """Chainage of the centreline point nearest to q, and its segment (ends extend straight)."""
    n = seg.shape[0]
    best = 1e300
    best_s = 0.0
    best_k = 0
    for k in range(n):
        L = seg[k, 1]
        if seg[k, 2] == 0.0:
            tx = seg[k, 9]
            ty = seg[k, 12]
            tz = seg[k, 15]
            wx = qx - seg[k, 6]
            wy = qy - seg[k, 7]
            wz = qz - seg[k, 8]
            u = wx * tx + wy * ty + wz * tz
            if u < 0.0 and k > 0:
                u = 0.0
            if u > L and k < n - 1:
                u = L
            ex = wx - u * tx
            ey = wy - u * ty
            ez = wz - u * tz
            d2 = ex * ex + ey * ey + ez * ez
        else:
            rb = seg[k, 3]
            wx = qx - seg[k, 24]
            wy = qy - seg[k, 25]
            wz = qz - seg[k, 26]
            e0x = seg[k, 9]
            e0y = seg[k, 12]
            e0z = seg[k, 15]
            a = wx * e0x + wy * e0y + wz * e0z
            b = -(wx * seg[k, 27] + wy * seg[k, 28] + wz * seg[k, 29])
            th = math.atan2(a, b)
            thmax = L / rb
            if th < 0.0:
                # pick the nearer end when beyond either end of the arc
                th = 0.0 if th > -0.5 * (_TWO_PI - thmax) else thmax
            elif th > thmax:
                th = thmax if th - thmax < 0.5 * (_TWO_PI - thmax) else 0.0
            st = math.sin(th)
            ct = math.cos(th)
            px = rb * (st * e0x - ct * seg[k, 27])
            py = rb * (st * e0y - ct * seg[k, 28])
            pz = rb * (st * e0z - ct * seg[k, 29])
            ex = wx - px
            ey = wy - py
            ez = wz - pz
            d2 = ex * ex + ey * ey + ez * ez
            u = th * rb
        if d2 < best:
            best = d2
            best_s = seg[k, 0] + u
            best_k = k
    return best_s, best_k


@njit(cache=True, inline="always")
def _smoother(x):
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


@njit(cache=True, inline="always")
def _rc(x):
    """Raised cosine: 1 at 0, 0 for |x| >= 1, C1."""
    if x <= -1.0 or x >= 1.0:
        return 0.0
    return 0.5 * (1.0 + math.cos(math.pi * x))


@njit(cache=True, inline="always")
def _wrap(a):
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True, inline="always")
def _window(s, lo, hi, ramp):
    return _smoother((s - lo) / ramp + 0.5) * (1.0 - _smoother((s - hi) / ramp + 0.5))


@njit(cache=True, inline="always")
def nominal_radius(seg, k, s):
    d0 = seg[k, 4]
    d1 = seg[k, 5]
    if d0 == d1:
        return 0.5 * d0
    u = (s - seg[k, 0]) / seg[k, 1]
    u = min(max(u, 0.0), 1.0)
    return 0.5 * (d0 + (d1 - d0) * u)


@njit(cache=True, inline="always")
def radius_nom_ov(seg, k, s, phi, ov):
    r = nominal_radius(seg, k, s)
    if ov[0] != 0.0:
        w = _window(s, ov[2], ov[3], 0.05)
        r *= 1.0 + ov[0] * w * math.cos(2.0 * (phi - ov[1]))
    return r


@njit(cache=True, inline="always")
def radius_at(seg, k, s, phi, ov, dfx):
    """True wall radius at chainage s, pipe angle phi (segment k contains s)."""
    r = radius_nom_ov(seg, k, s, phi, ov)
    for j in range(dfx.shape[0]):
        kind = dfx[j, 0]
        if kind == 0.0:
            at = dfx[j, 1]
            edge = dfx[j, 6]
            if s < at - edge or s > at + dfx[j, 2] + edge:
                continue
            w = _window(s, at, at + dfx[j, 2], edge)
            R2 = r + w * dfx[j, 3]
            e = w * dfx[j, 4]
            x = phi - dfx[j, 5]
            se = e * math.sin(x)
            r = e * math.cos(x) + math.sqrt(R2 * R2 - se * se)
        elif kind == 1.0:
            x = (s - dfx[j, 1]) / dfx[j, 2]
            if x <= -1.0 or x >= 1.0:
                continue
            r -= dfx[j, 3] * _rc(x) * _rc(_wrap(phi - dfx[j, 4]) / dfx[j, 5])
        elif kind == 2.0:
            hw = dfx[j, 2]
            x = s - dfx[j, 1]
            if abs(x) >= 3.0 * hw:
                continue
            a = abs(_wrap(phi - dfx[j, 5])) / dfx[j, 6]
            wa = 1.0 if a < 0.8 else _rc((a - 0.8) / 0.2)
            if wa == 0.0:
                continue
            g = dfx[j, 3] * _rc(x / hw) - dfx[j, 4] * _rc((abs(x) - 2.0 * hw) / hw)
            r += g * wa
        else:
            L = dfx[j, 2]
            x = (s - dfx[j, 1]) / L
            if x <= 0.0 or x >= 1.0:
                continue
            hw = dfx[j, 6]
            y = abs(_wrap(phi - dfx[j, 5])) * r
            if y >= 3.0 * hw:
                continue
            a = abs(2.0 * x - 1.0)
            wa = 1.0 if a < 0.8 else _rc((a - 0.8) / 0.2)
            g = dfx[j, 3] * _rc(y / hw) - dfx[j, 4] * _rc((y - 2.0 * hw) / hw)
            r += g * wa
    return r


@njit(cache=True, inline="always")
def water_depth(s, wat, wramp):
    d = 0.0
    for j in range(wat.shape[0]):
        if s > wat[j, 0] - wramp and s < wat[j, 1] + wramp:
            d = max(d, wat[j, 2] * _window(s, wat[j, 0], wat[j, 1], 2.0 * wramp))
    return d



@njit(cache=True)
def pipe_coords_kernel(P, seg, out):
    fr = np.empty(12)
    for i in range(P.shape[0]):
        s, k = nearest(seg, P[i, 0], P[i, 1], P[i, 2])
        frame_at(seg, k, s, fr)
        wx = P[i, 0] - fr[0]
        wy = P[i, 1] - fr[1]
        wz = P[i, 2] - fr[2]
        y = wx * fr[4] + wy * fr[7] + wz * fr[10]
        z = wx * fr[5] + wy * fr[8] + wz * fr[11]
        out[i, 0] = s
        out[i, 1] = math.sqrt(y * y + z * z)
        out[i, 2] = math.atan2(z, y)


@njit(cache=True)
def centreline_kernel(S, seg, out_p, out_R):
    fr = np.empty(12)
    for i in range(S.shape[0]):
        k = seg_index(seg, S[i])
        frame_at(seg, k, S[i], fr)
        for a in range(3):
            out_p[i, a] = fr[a]
            for b in range(3):
                out_R[i, a, b] = fr[3 + 3 * a + b]


@njit(cache=True)
def radius_kernel(S, PHI, seg, ov, dfx, out):
    for i in range(S.shape[0]):
        k = seg_index(seg, S[i])
        out[i] = radius_at(seg, k, S[i], PHI[i], ov, dfx)


@njit(cache=True)
def water_kernel(S, wat, wramp, out):
    for i in range(S.shape[0]):
        out[i] = water_depth(S[i], wat, wramp)
