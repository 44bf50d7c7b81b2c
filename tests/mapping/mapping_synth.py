"""Synthetic geometry for the mapping tests: cylinders, tori, rings, ray-cast images.

Truth comes from geometry here, never from the code under test.
"""

from __future__ import annotations

import numpy as np

from pipeodo.core.camera import FisheyeCamera


def orthonormal(d):
    d = np.asarray(d, float) / np.linalg.norm(d)
    seed = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    u = seed - (seed @ d) * d
    u /= np.linalg.norm(u)
    return d, u, np.cross(d, u)


def ring_on_cylinder(c, d, radius, normal, offset, phi):
    """Exact intersection of the cylinder (point c, direction d, radius) with the plane n.p = offset."""
    d, u, w = orthonormal(d)
    normal = np.asarray(normal, float)
    base = c + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w)
    s = (offset - base @ normal) / (d @ normal)
    return base + s[:, None] * d


def dist_to_cylinder(p, c, d, radius):
    d = np.asarray(d, float) / np.linalg.norm(d)
    q = p - c
    return np.linalg.norm(q - (q @ d)[:, None] * d, axis=1) - radius


def ray_cylinder(o, rays, c, d, radius):
    """Range along unit rays from o to the inside wall of a cylinder (o inside)."""
    d = np.asarray(d, float) / np.linalg.norm(d)
    oc = o - c
    rp = rays - (rays @ d)[..., None] * d
    op = oc - (oc @ d) * d
    A = (rp * rp).sum(-1)
    B = 2 * (rp @ op)
    C = op @ op - radius**2
    disc = np.maximum(B * B - 4 * A * C, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-B + np.sqrt(disc)) / (2 * A)
    return np.where(A > 1e-12, t, np.inf)


def default_camera(k=(0.0, 0.0, 0.0, 0.0)):
    return FisheyeCamera(640, 480, 190.0, 190.0, 319.5, 239.5, tuple(k))


def cylinder_cloud(rng, n, c, d, radius, s_range, noise):
    d, u, w = orthonormal(d)
    phi = rng.uniform(0, 2 * np.pi, n)
    s = rng.uniform(*s_range, n)
    p = c + s[:, None] * d + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w)
    return p + rng.normal(0, noise, p.shape)


def torus_cloud(rng, n, bend_radius, tube_radius, angle, noise):
    """Elbow: torus section about the z axis, centre of the bend at (-bend_radius, 0, 0) in a
    frame whose pipe axis starts at the origin heading +y... returned in a frame where the
    pipe axis at the start is +z (looking into the elbow) and the start is at the origin."""
    th = rng.uniform(0, angle, 4 * n)  # angle along the bend
    ph = rng.uniform(0, 2 * np.pi, 4 * n)
    # area-uniform on the surface: accept with probability rho / (bend + tube)
    keep = rng.random(4 * n) < (bend_radius + tube_radius * np.cos(ph)) / (bend_radius + tube_radius)
    th, ph = th[keep][:n], ph[keep][:n]
    rho = bend_radius + tube_radius * np.cos(ph)
    # bend in the x-z plane, centre at (bend_radius, 0, 0): centreline starts at origin along +z
    x = bend_radius - rho * np.cos(th)
    z = rho * np.sin(th)
    y = tube_radius * np.sin(ph)
    p = np.column_stack([x, y, z])
    return p + rng.normal(0, noise, p.shape)
