"""Procedural wall texture in pipe coordinates (chainage s, pipe angle phi), per material.

A periodic tile (1 m of chainage x the full circumference, 768 x 768 texels, stored as uint8) is
synthesised once per world from the seed with FFT-filtered noise, so it wraps
seamlessly around the pipe. Each pipe section (``joint_spacing_m`` long) reads the tile with
its own random chainage/angle offset, and joints are dark rings, so neighbouring sections
differ and joints are visible as in real pipe. Materials:

* ``cast_iron``: dark iron with orange-brown rust blotches and pits (rich in corners);
* ``steel``: grey mill scale, sparse rust patches, fine scratches;
* ``concrete``: grey with aggregate speckle and stains;
* ``painted``: near-uniform paint with a few sparse marks (few features, as real ducts);
* ``pvc``: almost uniform.

Crack grooves (defects) are darkened. Values are BGR reflectance in [0, 1].
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TILE_S_M = 1.0
TILE_NS = 768
TILE_NPHI = 768


def _periodic_noise(shape: tuple[int, int], sigma_px: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """Unit-variance Gaussian-filtered white noise that wraps in both axes."""
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    g = np.exp(-2.0 * np.pi**2 * ((fy * sigma_px[0]) ** 2 + (fx * sigma_px[1]) ** 2))
    out = np.fft.irfft2(np.fft.rfft2(white) * g, s=shape)
    return (out - out.mean()) / (out.std() + 1e-12)


def _smooth_threshold(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    y = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return y * y * (3.0 - 2.0 * y)


def _spots(shape, density: float, sigma_px: float, rng) -> np.ndarray:
    """Sparse blurred dots (0..1), ``density`` dots per texel."""
    img = np.zeros(shape)
    n = rng.poisson(density * shape[0] * shape[1])
    img[rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)] = 1.0
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    g = np.exp(-2.0 * np.pi**2 * ((fy * sigma_px) ** 2 + (fx * sigma_px) ** 2))
    out = np.fft.irfft2(np.fft.rfft2(img) * g, s=shape) * (2 * np.pi * sigma_px**2)
    return np.clip(out, 0.0, 1.0)


def make_tile(material: str, rng: np.random.Generator, contrast: float = 1.0) -> np.ndarray:
    """(TILE_NS, TILE_NPHI, 3) uint8 BGR reflectance tile (255 = 1) for a material."""
    sh = (TILE_NS, TILE_NPHI)
    grain = _periodic_noise(sh, (0.7, 0.7), rng)
    if material == "cast_iron":
        base = np.array([0.20, 0.23, 0.26])
        rust = np.array([0.10, 0.24, 0.47])
        blot = _smooth_threshold(_periodic_noise(sh, (30, 30), rng) + 0.6 * _periodic_noise(sh, (6, 6), rng), 0.1, 0.6)
        pits = _spots(sh, 2e-3, 1.5, rng)
        shade = 1.0 + 0.12 * _periodic_noise(sh, (3, 3), rng) + 0.05 * grain
        img = (base * (1 - blot[..., None]) + rust * blot[..., None]) * shade[..., None]
        img *= (1.0 - 0.7 * pits)[..., None]
    elif material == "steel":
        base = np.array([0.40, 0.41, 0.42])
        rust = np.array([0.15, 0.28, 0.45])
        blot = _smooth_threshold(_periodic_noise(sh, (40, 40), rng), 0.9, 1.4)
        scratches = _smooth_threshold(np.abs(_periodic_noise(sh, (0.7, 60), rng)), 2.2, 3.0)
        shade = 1.0 + 0.08 * _periodic_noise(sh, (4, 4), rng) + 0.04 * grain
        img = (base * (1 - blot[..., None]) + rust * blot[..., None]) * shade[..., None]
        img *= (1.0 + 0.4 * scratches)[..., None]
    elif material == "concrete":
        base = np.array([0.50, 0.52, 0.53])
        agg = _periodic_noise(sh, (2.0, 2.0), rng)
        light = _smooth_threshold(agg, 1.2, 1.8)
        dark = _smooth_threshold(-agg, 1.3, 1.9)
        stain = _periodic_noise(sh, (50, 50), rng)
        shade = 1.0 + 0.1 * stain + 0.06 * grain + 0.25 * light - 0.35 * dark
        img = base * shade[..., None]
    elif material == "painted":
        base = np.array([0.72, 0.75, 0.76])
        marks = _spots(sh, 2e-5, 2.0, rng)
        shade = 1.0 + 0.01 * grain + 0.02 * _periodic_noise(sh, (80, 80), rng) - 0.6 * marks
        img = base * shade[..., None]
    elif material == "pvc":
        base = np.array([0.62, 0.66, 0.68])
        shade = 1.0 + 0.005 * grain + 0.01 * _periodic_noise(sh, (100, 100), rng)
        img = base * shade[..., None]
    else:  # pragma: no cover - the scenario schema restricts materials
        raise ValueError(material)
    mean = img.mean(axis=(0, 1))
    img = mean + contrast * (img - mean)
    return np.clip(img * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)


@njit(cache=True, inline="always")
def _crack_dark(dfx, s, phi):
    dark = 1.0
    for d in range(dfx.shape[0]):
        kind = dfx[d, 0]
        if kind == 2.0:
            if abs(s - dfx[d, 1]) < dfx[d, 2]:
                a = abs((phi - dfx[d, 5] + math.pi) % (2.0 * math.pi) - math.pi)
                if a < dfx[d, 6]:
                    dark *= 0.25
        elif kind == 3.0:
            if s > dfx[d, 1] and s < dfx[d, 1] + dfx[d, 2]:
                a = abs((phi - dfx[d, 5] + math.pi) % (2.0 * math.pi) - math.pi)
                if a * dfx[d, 7] < dfx[d, 6]:  # arc distance (nominal radius in column 7) < half width
                    dark *= 0.25
    return dark


@njit(cache=True, inline="always", fastmath=True)
def tex_sample(tile, spacing, off_s, off_phi, joint_w, dfx, s, phi):
    """Bilinear, wrapped tile lookup at (s, phi) with per-section offsets; dark joints, cracks.

    ``tile`` is the padded tile (:attr:`WallTexture.tile_pad`: one wrapped extra row and
    column, so the four texels never need a wrap test). Returns (b, g, r) in [0, 1]."""
    vb, vg, vr = tex_plain(tile, spacing, off_s, off_phi, joint_w, s, phi)
    if dfx.shape[0] > 0:
        dk = _crack_dark(dfx, s, phi)
        vb *= dk
        vg *= dk
        vr *= dk
    return vb, vg, vr


@njit(cache=True, inline="always", fastmath=True)
def tex_plain(tile, spacing, off_s, off_phi, joint_w, s, phi):
    """:func:`tex_sample` without cracks (branch- and loop-free, so loops over it vectorise)."""
    ns = tile.shape[0] - 1
    nphi = tile.shape[1] - 1
    nsec = off_s.shape[0]
    jf = np.floor(s / spacing)  # float floor (math.floor returns int64: 2x slower here)
    u = s - jf * spacing
    jj = int(jf) & (nsec - 1)  # nsec is a power of two
    fs = (u + off_s[jj]) * (ns / TILE_S_M)
    fs -= ns * np.floor(fs * (1.0 / ns))
    fp = (phi + off_phi[jj]) * (nphi / (2.0 * math.pi))
    fp -= nphi * np.floor(fp * (1.0 / nphi))
    a0 = min(max(int(fs), 0), ns - 1)
    b0 = min(max(int(fp), 0), nphi - 1)
    ws = min(max(fs - a0, 0.0), 1.0)
    wp = min(max(fp - b0, 0.0), 1.0)
    xj = min(min(u, spacing - u) * (1.0 / joint_w), 1.0)  # dark joint ring (branch-free)
    dark = (0.35 + 0.65 * xj * xj) * (1.0 / 255.0)
    w00 = (1 - ws) * (1 - wp) * dark
    w10 = ws * (1 - wp) * dark
    w01 = (1 - ws) * wp * dark
    w11 = ws * wp * dark
    vb = tile[a0, b0, 0] * w00 + tile[a0 + 1, b0, 0] * w10 + tile[a0, b0 + 1, 0] * w01 + tile[a0 + 1, b0 + 1, 0] * w11
    vg = tile[a0, b0, 1] * w00 + tile[a0 + 1, b0, 1] * w10 + tile[a0, b0 + 1, 1] * w01 + tile[a0 + 1, b0 + 1, 1] * w11
    vr = tile[a0, b0, 2] * w00 + tile[a0 + 1, b0, 2] * w10 + tile[a0, b0 + 1, 2] * w01 + tile[a0 + 1, b0 + 1, 2] * w11
    return vb, vg, vr


@njit(cache=True, fastmath=True)
def albedo_plain(S, PHI, mask, tile, spacing, off_s, off_phi, joint_w, out):
    """out[i] = tex_sample(S[i], PHI[i]) without cracks where mask[i] == 1 (out is left as it
    is elsewhere). S, PHI (H*W,) finite where masked, mask (H*W,) int8, out (H*W, 3) float32."""
    for i in range(S.shape[0]):
        if mask[i] != 1:
            continue
        vb, vg, vr = tex_plain(tile, spacing, off_s, off_phi, joint_w, S[i], PHI[i])
        out[i, 0] = vb
        out[i, 1] = vg
        out[i, 2] = vr


@njit(cache=True)
def crack_darken(S, PHI, dfx, out):
    """Multiply out[i] by the crack darkening at (S[i], PHI[i]); pixels outside every crack's
    chainage interval are skipped by one range test."""
    if dfx.shape[0] == 0:
        return
    lo = 1e300
    hi = -1e300
    for d in range(dfx.shape[0]):
        if dfx[d, 0] == 2.0:
            lo = min(lo, dfx[d, 1] - dfx[d, 2])
            hi = max(hi, dfx[d, 1] + dfx[d, 2])
        else:
            lo = min(lo, dfx[d, 1])
            hi = max(hi, dfx[d, 1] + dfx[d, 2])
    for i in range(S.shape[0]):
        s = S[i]
        if s < lo or s > hi or not (s == s):
            continue
        dk = _crack_dark(dfx, s, PHI[i])
        if dk != 1.0:
            out[i, 0] *= dk
            out[i, 1] *= dk
            out[i, 2] *= dk


@njit(cache=True)
def albedo_kernel(S, PHI, tile, spacing, off_s, off_phi, joint_w, dfx, out):
    for i in range(S.shape[0]):
        s = S[i]
        if not (s == s):
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 0.0
            continue
        vb, vg, vr = tex_sample(tile, spacing, off_s, off_phi, joint_w, dfx, s, PHI[i])
        out[i, 0] = vb
        out[i, 1] = vg
        out[i, 2] = vr


class WallTexture:
    """Albedo of the wall of a :class:`~pipeodo.services.sim.world.PipeWorld` (built lazily by it)."""

    def __init__(self, env, seed: int = 0):
        rng = np.random.default_rng([int(seed), 0x7E47])
        self.tile = make_tile(env.material, rng, env.texture_contrast)
        # one wrapped extra row (chainage) and column (angle) for wrap-free bilinear lookups
        self.tile_pad = np.ascontiguousarray(np.pad(self.tile, ((0, 1), (0, 1), (0, 0)), mode="wrap"))
        self.spacing = float(env.joint_spacing_m)
        nsec = 64  # a power of two (the kernel masks the section index)
        self.off_s = rng.uniform(0.0, TILE_S_M, nsec)
        self.off_phi = rng.uniform(0.0, 2 * np.pi, nsec)
        self.joint_w = 0.006
        self._dfx = None

    def bind_defects(self, dfx: np.ndarray) -> None:
        """Defect table of the world (pipeodo.services.sim.pipe_geometry layout); only cracks darken the texture."""
        dfx = np.asarray(dfx, dtype=np.float64).reshape(-1, 8)
        self._dfx = np.ascontiguousarray(dfx[(dfx[:, 0] == 2.0) | (dfx[:, 0] == 3.0)])

    def albedo(self, s, phi) -> np.ndarray:
        S, PHI = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        out = np.empty((S.size, 3), dtype=np.float32)
        dfx = self._dfx if self._dfx is not None else np.zeros((0, 8))
        albedo_kernel(np.ascontiguousarray(S.ravel()), np.ascontiguousarray(PHI.ravel()), self.tile_pad, self.spacing,
                      self.off_s, self.off_phi, self.joint_w, dfx, out)
        return out.reshape(S.shape + (3,))
