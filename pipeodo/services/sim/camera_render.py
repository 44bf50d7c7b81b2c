"""Camera frames by ray casting the true pipe: LED-lit visual frames and laser-ring profile frames.

Visual frame (LED on): the wall geometry is ray cast on a grid ``lowres`` times coarser than
the image (pixel-centre aligned) and upsampled bilinearly (chainage, pipe angle unwrapped per
cell, and irradiance are smooth across the wall; the (s, phi) interpolation moves the texture by
< 0.05 px, tests/sim/test_render.py); the albedo is looked up at every full-resolution pixel's
interpolated (s, phi), so the texture stays fixed to the wall (three flat numba passes:
interpolate, texture, noise + clamp).
Irradiance = led_power * cos(incidence) * beam(theta) / (range / 0.15 m)^falloff + ambient(s),
scaled by a per-frame auto exposure (the 98th percentile of the wall irradiance times the
material's bright albedo at 85 % of full scale), times vignetting 1 - v (theta / theta_max)^2, plus Gaussian read
noise (robot.camera.sim).
Fog: contrast loss c mixes the image with its mean veil, then a Gaussian blur.

Profile frame (LED off, laser on): the laser plane ``n_C . p_C = offset`` is intersected with
the true wall by casting rays *inside the plane* from its foot point (so the ring is exactly
where plane and wall meet), the hits are projected with the fisheye model and the stripe is
splatted as a Gaussian across the projected curve (FWHM = robot.laser.stripe_width_px), with
multiplicative speckle along it. The dark wall shows only ambient daylight near the ends.
Both are (H, W, 3) uint8 BGR.
"""

from __future__ import annotations

import math
import zlib

import cv2
import numpy as np
from numba import njit

from pipeodo.core.camera import FisheyeCamera
from pipeodo.core.config import RobotDescription
from pipeodo.core.errors import ConfigError
from pipeodo.services.sim.texture import albedo_plain, crack_darken
from pipeodo.services.sim.world import RayHits

R_REF_M = 0.15
AE_TARGET = 0.85  # auto exposure: 98th percentile of wall irradiance x bright albedo -> 85 % of full scale
AE_GAIN_MIN, AE_GAIN_MAX = 0.3, 30.0


@njit(cache=True, inline="always")
def _wrap(d):
    if d > math.pi:
        return d - 2.0 * math.pi
    if d < -math.pi:
        return d + 2.0 * math.pi
    return d


@njit(cache=True, fastmath=True)
def _interp_visual(E, S, PH, surf, H, W, F, vign, G, Sf, PHf, code):
    """Per full-resolution pixel, from the coarse grids (E irradiance, S chainage, PH pipe angle):
    G = 255 irradiance x vignetting, (Sf, PHf) the wall coordinates of the pixel's hit (bilinear in
    (s, phi), the texture is then sampled at them), code 0 black, 1 textured wall, 2 water,
    3 white (daylight through an open end). Arrays are flat (H*W,).

    The coarse samples sit at full-resolution pixel coordinates (i + 0.5) F - 0.5; pixels are
    visited cell by cell (the F x F pixels between four coarse samples share their corners).
    """
    hc = E.shape[0]
    wc = E.shape[1]
    half = F // 2
    invF = 1.0 / F
    for cy in range(-1, hc):
        y0 = min(max(cy, 0), hc - 2)
        y1 = y0 + 1
        v_lo = 0 if cy < 0 else cy * F + half
        v_hi = H if cy >= hc - 1 else (cy + 1) * F + half
        if cy < 0:
            v_hi = half
        for cx in range(-1, wc):
            x0 = min(max(cx, 0), wc - 2)
            x1 = x0 + 1
            u_lo = 0 if cx < 0 else cx * F + half
            u_hi = W if cx >= wc - 1 else (cx + 1) * F + half
            if cx < 0:
                u_hi = half
            e00 = E[y0, x0]
            e01 = E[y0, x1]
            e10 = E[y1, x0]
            e11 = E[y1, x1]
            m00 = 1.0 if surf[y0, x0] == 1 else 0.0
            m01 = 1.0 if surf[y0, x1] == 1 else 0.0
            m10 = 1.0 if surf[y1, x0] == 1 else 0.0
            m11 = 1.0 if surf[y1, x1] == 1 else 0.0
            wet = surf[y0, x0] == 2 or surf[y0, x1] == 2 or surf[y1, x0] == 2 or surf[y1, x1] == 2
            s00 = S[y0, x0]
            s01 = S[y0, x1]
            s10 = S[y1, x0]
            s11 = S[y1, x1]
            pr = PH[y0, x0] if m00 else (PH[y0, x1] if m01 else (PH[y1, x0] if m10 else PH[y1, x1]))
            p00 = _wrap(PH[y0, x0] - pr)
            p01 = _wrap(PH[y0, x1] - pr)
            p10 = _wrap(PH[y1, x0] - pr)
            p11 = _wrap(PH[y1, x1] - pr)
            for v in range(v_lo, v_hi):
                wy = min(max((v + 0.5) * invF - 0.5 - y0, 0.0), 1.0)
                for u in range(u_lo, u_hi):
                    wx = min(max((u + 0.5) * invF - 0.5 - x0, 0.0), 1.0)
                    w00 = (1 - wx) * (1 - wy)
                    w01 = wx * (1 - wy)
                    w10 = (1 - wx) * wy
                    w11 = wx * wy
                    i = v * W + u
                    g = 255.0 * (e00 * w00 + e01 * w01 + e10 * w10 + e11 * w11) * vign[v, u]
                    G[i] = g
                    q00 = w00 * m00
                    q01 = w01 * m01
                    q10 = w10 * m10
                    q11 = w11 * m11
                    sw = q00 + q01 + q10 + q11
                    Sf[i] = 0.0
                    PHf[i] = 0.0
                    if g < 0.25:  # black: the texture would not show
                        code[i] = 0
                    elif sw > 0.5:
                        inv = 1.0 / sw
                        Sf[i] = (s00 * q00 + s01 * q01 + s10 * q10 + s11 * q11) * inv
                        PHf[i] = (p00 * q00 + p01 * q01 + p10 * q10 + p11 * q11) * inv + pr
                        code[i] = 1
                    elif wet:
                        code[i] = 2
                    else:
                        code[i] = 3


@njit(cache=True, fastmath=True)
def _finish_visual(G, code, alb, noise, noise_off, read_noise, water_bgr, out):
    """uint8 BGR out (flat (H*W, 3)) = G x albedo (texture, water, white or black) + read noise."""
    nn = noise.shape[0]
    k = noise_off % (nn - 3)
    for i in range(G.shape[0]):
        c = code[i]
        g = G[i]
        if c == 1:
            a0 = alb[i, 0]
            a1 = alb[i, 1]
            a2 = alb[i, 2]
        elif c == 2:
            a0 = water_bgr[0]
            a1 = water_bgr[1]
            a2 = water_bgr[2]
        elif c == 3:
            a0 = 1.0
            a1 = 1.0
            a2 = 1.0
        else:
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
        c0 = g * a0 + read_noise * noise[k] + 0.5
        c1 = g * a1 + read_noise * noise[k + 1] + 0.5
        c2 = g * a2 + read_noise * noise[k + 2] + 0.5
        out[i, 0] = min(max(c0, 0.0), 255.0)
        out[i, 1] = min(max(c1, 0.0), 255.0)
        out[i, 2] = min(max(c2, 0.0), 255.0)
        k += 3
        if k + 3 > nn:
            k = 0


@njit(cache=True, fastmath=True)
def _splat_stripe(uv, ok, inten, sigma, img):
    """max-splat a Gaussian (sigma px) across the polyline uv[i] -> uv[i+1] (both ok)."""
    H = img.shape[0]
    W = img.shape[1]
    rad = 3.5 * sigma
    inv2s2 = 1.0 / (2.0 * sigma * sigma)
    n = uv.shape[0]
    for i in range(n):
        j = (i + 1) % n
        if not (ok[i] and ok[j]):
            continue
        ax = uv[i, 0]
        ay = uv[i, 1]
        bx = uv[j, 0]
        by = uv[j, 1]
        dx = bx - ax
        dy = by - ay
        L2 = dx * dx + dy * dy
        if L2 > 100.0:  # a jump (occlusion/edge): do not bridge it
            continue
        u0 = max(int(math.floor(min(ax, bx) - rad)), 0)
        u1 = min(int(math.ceil(max(ax, bx) + rad)), W - 1)
        v0 = max(int(math.floor(min(ay, by) - rad)), 0)
        v1 = min(int(math.ceil(max(ay, by) + rad)), H - 1)
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                px = u - ax
                py = v - ay
                t = 0.0
                if L2 > 0.0:
                    t = (px * dx + py * dy) / L2
                    t = min(max(t, 0.0), 1.0)
                ex = px - t * dx
                ey = py - t * dy
                d2 = ex * ex + ey * ey
                if d2 > rad * rad:
                    continue
                val = (inten[i] * (1.0 - t) + inten[j] * t) * math.exp(-d2 * inv2s2)
                if val > img[v, u]:
                    img[v, u] = val


@njit(cache=True, fastmath=True)
def _compose_profile(stripe, bg, noise, noise_off, read_noise, out):
    """uint8 BGR: dark background + red stripe (a little green/blue spill) + read noise."""
    H = stripe.shape[0]
    W = stripe.shape[1]
    nn = noise.shape[0]
    k = noise_off
    for v in range(H):
        for u in range(W):
            st = stripe[v, u]
            b = bg[v, u]
            x0 = b + 0.04 * st + read_noise * noise[k] + 0.5
            x1 = b + 0.12 * st + read_noise * noise[k + 1] + 0.5
            x2 = b + st + read_noise * noise[k + 2] + 0.5
            out[v, u, 0] = min(max(x0, 0.0), 255.0)
            out[v, u, 1] = min(max(x1, 0.0), 255.0)
            out[v, u, 2] = min(max(x2, 0.0), 255.0)
            k += 3
            if k + 3 > nn:
                k = 0


class CameraRenderer:
    """Renders visual and profile frames of the robot's fisheye camera in a PipeWorld."""

    def __init__(self, world, robot: RobotDescription, lowres: int = 4, ring_samples: int = 2048,
                 laser_peak_dn: float = 230.0):
        cam_cfg = robot.camera
        self.world = world
        self.robot = robot
        self.camera = FisheyeCamera.from_config(cam_cfg)
        self.H, self.W = cam_cfg.height, cam_cfg.width
        if self.H % lowres or self.W % lowres:
            raise ConfigError(f"camera {self.W}x{self.H}: size must be a multiple of the render factor {lowres}")
        self.F = int(lowres)
        hc, wc = self.H // self.F, self.W // self.F
        v, u = np.mgrid[0:hc, 0:wc].astype(np.float64)
        uv = np.stack([(u + 0.5) * self.F - 0.5, (v + 0.5) * self.F - 0.5], axis=-1)
        self.rays_coarse_C = self.camera.unproject(uv).reshape(-1, 3)
        self.coarse_shape = (hc, wc)
        # an even coarser grid for the (smooth) ambient light of profile frames
        fa = 4 * self.F if (self.H % (4 * self.F) == 0 and self.W % (4 * self.F) == 0) else self.F
        va, ua = np.mgrid[0:self.H // fa, 0:self.W // fa].astype(np.float64)
        uva = np.stack([(ua + 0.5) * fa - 0.5, (va + 0.5) * fa - 0.5], axis=-1)
        self.rays_ambient_C = self.camera.unproject(uva).reshape(-1, 3)
        self.ambient_shape = (self.H // fa, self.W // fa)
        theta_c = np.arccos(np.clip(self.rays_coarse_C[:, 2], -1, 1))
        self.beam_coarse = np.clip(np.cos(theta_c), 0.0, None) ** 0.5  # wide LED beam
        self._lit = self.beam_coarse > 0.0
        rays_full = self.camera.pixel_rays()
        theta = np.arccos(np.clip(rays_full[..., 2], -1.0, 1.0))
        tmax = float(theta.max())
        self.vignetting = (1.0 - cam_cfg.sim.vignetting * (theta / tmax) ** 2).astype(np.float64)
        self.T_BC = cam_cfg.T_BC.matrix()
        # laser plane basis in C
        n = np.array(robot.laser.normal_C, dtype=np.float64)
        a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(n, a)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        psi = np.linspace(0.0, 2 * np.pi, ring_samples, endpoint=False)
        self.laser_foot_C = n * robot.laser.offset_m
        self.laser_dirs_C = np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2
        self.stripe_sigma_px = robot.laser.stripe_width_px / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        self.laser_peak_dn = float(laser_peak_dn)
        seed = int(getattr(world, "seed", 0))
        nrng = np.random.default_rng([seed, 0xCA3])
        self._noise = nrng.standard_normal(self.H * self.W * 3 + 7919).astype(np.float32)
        self._tex = world.texture
        # bright end of the material (95th percentile of the brightest channel), for auto exposure
        self._tex_hi = float(np.quantile(self._tex.tile[::4, ::4].max(axis=-1), 0.95)) / 255.0
        self._water_bgr = np.array([0.10, 0.12, 0.12])
        n = self.H * self.W  # per-frame work buffers of the visual compose (reused, overwritten)
        self._buf_G = np.empty(n, dtype=np.float32)
        self._buf_S = np.empty(n)
        self._buf_PH = np.empty(n)
        self._buf_code = np.empty(n, dtype=np.int8)
        self._buf_alb = np.empty((n, 3), dtype=np.float32)
        self._seed = seed

    # ------------------------------------------------------------------ helpers
    def _rng(self, t_s: float, kind: str) -> np.random.Generator:
        return np.random.default_rng(
            [self._seed, zlib.crc32(kind.encode()), int(round(t_s * 1e9)) & 0x7FFFFFFFFFFFFFFF]
        )

    def T_WC(self, T_WB: np.ndarray) -> np.ndarray:
        return np.asarray(T_WB, dtype=np.float64) @ self.T_BC

    def _coarse(self, T_WC: np.ndarray, lit_only: bool = False):
        if not lit_only:
            D = self.rays_coarse_C @ T_WC[:3, :3].T
            return self.world.raycast(T_WC[:3, 3], D)
        # rays at or beyond 90 deg from the optical axis get no LED light (beam = 0): not cast
        D = self.rays_coarse_C[self._lit] @ T_WC[:3, :3].T
        h = self.world.raycast(T_WC[:3, 3], D)
        n = self.rays_coarse_C.shape[0]
        out = RayHits(np.full(n, np.inf), np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, np.int8), np.zeros(n))
        out.range_m[self._lit] = h.range_m
        out.s[self._lit] = h.s
        out.phi[self._lit] = h.phi
        out.surface[self._lit] = h.surface
        out.cos_incidence[self._lit] = h.cos_incidence
        return out

    def _ambient_bgr(self, hits) -> np.ndarray:
        amb = np.where(hits.surface > 0, self.world.ambient(np.nan_to_num(hits.s, nan=0.0)), 0.0)
        return amb

    # ------------------------------------------------------------------ frames
    def render(self, t_s: float, T_WB: np.ndarray, kind: str, rng: np.random.Generator | None = None) -> np.ndarray:
        """(H, W, 3) uint8 BGR frame of ``kind`` "visual" or "profile" at pose T_WB."""
        rng = rng if rng is not None else self._rng(t_s, kind)
        if kind == "visual":
            return self.render_visual(t_s, T_WB, rng)
        if kind == "profile":
            return self.render_profile(t_s, T_WB, rng)
        raise ConfigError(f"camera render: kind must be 'visual' or 'profile' (got {kind!r})")

    def render_visual(self, t_s: float, T_WB: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        T_WC = self.T_WC(T_WB)
        lit = self.world.env.lighting
        s_cam = float(self.world.pipe_coords(T_WC[:3, 3])[0])
        amb_max = float(np.max(self.world.ambient(np.array([s_cam - 0.3, s_cam + 8.0]))))
        lit_only = amb_max * 255.0 < 0.5
        h = self._coarse(T_WC, lit_only=lit_only)
        fall = self.robot.camera.sim.led_falloff_exponent
        rng_m = np.where(h.surface > 0, h.range_m, 1.0)
        E = lit.led_power * h.cos_incidence * self.beam_coarse / np.maximum(rng_m / R_REF_M, 0.2) ** fall
        E = np.where(h.surface > 0, E, 0.0) + self._ambient_bgr(h)
        # auto exposure: the brightest 2 % of the wall at AE_TARGET of full scale
        wall = E[h.surface == 1]
        q = float(np.quantile(wall, 0.98)) if wall.size else 1.0
        E = E * float(np.clip(AE_TARGET / max(q * self._tex_hi, 1e-6), AE_GAIN_MIN, AE_GAIN_MAX))
        E = np.where(h.surface == 0, lit.ambient_at_ends * 1.5, E)  # daylight through an open end
        if lit_only:
            E[~self._lit] = 0.0  # not cast: no LED light there and no daylight this deep inside
        hc, wc = self.coarse_shape
        surf = h.surface.reshape(hc, wc)
        S = np.nan_to_num(h.s, nan=0.0).reshape(hc, wc)
        PH = np.nan_to_num(h.phi).reshape(hc, wc)
        tex = self._tex
        n = self.H * self.W
        G, Sf, PHf, code, alb = self._buf_G, self._buf_S, self._buf_PH, self._buf_code, self._buf_alb
        _interp_visual(E.reshape(hc, wc), S, PH, surf, self.H, self.W, self.F, self.vignetting, G, Sf, PHf, code)
        albedo_plain(Sf, PHf, code, tex.tile_pad, tex.spacing, tex.off_s, tex.off_phi, tex.joint_w, alb)
        if tex._dfx is not None and tex._dfx.shape[0]:
            crack_darken(Sf, PHf, tex._dfx, alb)
        out = np.empty((self.H, self.W, 3), dtype=np.uint8)
        _finish_visual(G, code, alb, self._noise, int(rng.integers(0, self._noise.size)),
                       float(self.robot.camera.sim.read_noise_dn), self._water_bgr, out.reshape(n, 3))
        loss, blur = self.world.fog(t_s, s_cam)
        if loss > 0 or blur > 0:
            out = np.clip(self._fog(out.astype(np.float32), loss, blur) + 0.5, 0, 255).astype(np.uint8)
        return out

    @staticmethod
    def _fog(img: np.ndarray, loss: float, blur: float) -> np.ndarray:
        veil = img.reshape(-1, 3).mean(axis=0)
        img = (1.0 - loss) * img + loss * veil
        if blur > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=blur, sigmaY=blur)
        return img

    def ring_points_W(self, T_WB: np.ndarray):
        """True laser-ring points: (hits, (N, 3) p_W) where the laser plane meets the wall."""
        T_WC = self.T_WC(T_WB)
        O = T_WC[:3, :3] @ self.laser_foot_C + T_WC[:3, 3]
        D = self.laser_dirs_C @ T_WC[:3, :3].T
        h = self.world.raycast(O, D)
        P = O + D * np.where(h.surface > 0, h.range_m, 0.0)[:, None]
        return h, P

    def render_profile(self, t_s: float, T_WB: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        T_WC = self.T_WC(T_WB)
        h, P_W = self.ring_points_W(T_WB)
        P_C = (P_W - T_WC[:3, 3]) @ T_WC[:3, :3]
        uv, valid = self.camera.project(P_C)
        ok = valid & (h.surface > 0)
        n = len(ok)
        speck = np.exp(0.25 * np.convolve(rng.standard_normal(n + 8), np.ones(9) / 3.0, mode="valid")[:n])
        gain = np.where(h.surface == 2, 0.35, 1.0) * np.clip(
            R_REF_M / np.maximum(np.nan_to_num(h.range_m, nan=1.0), 1e-3), 0.4, 1.5
        )
        inten = self.laser_peak_dn * np.clip(speck * gain, 0.2, 1.6)
        stripe = np.zeros((self.H, self.W), dtype=np.float32)
        _splat_stripe(np.ascontiguousarray(uv), ok, inten, self.stripe_sigma_px, stripe)
        # dark wall: ambient daylight near the ends only (a coarse ray cast; skipped deep inside)
        s_cam = float(self.world.pipe_coords(T_WC[:3, 3])[0])
        amb_max = float(np.max(self.world.ambient(np.array([s_cam - 0.3, s_cam + 8.0]))))
        if amb_max * 255.0 * 0.4 > 2.0:
            D = self.rays_ambient_C @ T_WC[:3, :3].T
            hc = self.world.raycast(T_WC[:3, 3], D)
            E = self._ambient_bgr(hc)
            E = np.where(hc.surface == 0, self.world.env.lighting.ambient_at_ends * 1.5, E)
            bg = cv2.resize(E.reshape(self.ambient_shape).astype(np.float32), (self.W, self.H),
                            interpolation=cv2.INTER_LINEAR)
            bg = (255.0 * 0.4) * bg
        else:
            bg = np.zeros((self.H, self.W), dtype=np.float32)
        rn = float(self.robot.camera.sim.read_noise_dn)
        loss, blur = self.world.fog(t_s, s_cam)
        if loss > 0 or blur > 0:
            off = int(rng.integers(0, self._noise.size - self.H * self.W * 3))
            noise = self._noise[off: off + self.H * self.W * 3].reshape(self.H, self.W, 3)
            img = np.empty((self.H, self.W, 3), dtype=np.float32)
            img[..., 0] = bg + 0.04 * stripe + rn * noise[..., 0]
            img[..., 1] = bg + 0.12 * stripe + rn * noise[..., 1]
            img[..., 2] = bg + stripe + rn * noise[..., 2]
            img = self._fog(img, loss, blur)
            return np.clip(img + 0.5, 0, 255).astype(np.uint8)
        out = np.empty((self.H, self.W, 3), dtype=np.uint8)
        _compose_profile(stripe, bg.astype(np.float32), self._noise, int(rng.integers(0, self._noise.size)), rn, out)
        return out
