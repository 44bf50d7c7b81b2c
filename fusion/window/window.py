"""Keyframe window: collects keyframes (filter state + covariance) and the measurements
between them, builds the factors and refines by sparse least squares (fusion.window.solver).

Keyframes are offered by the filter (``offer_keyframe(t_ns, x, P)``, nominal state in the
:mod:`fusion.state` layout and its error covariance); one is taken every ``keyframe_every_s``
seconds or ``keyframe_every_m`` metres of travel, at most ``max_keyframes`` are kept (the oldest
is dropped). The first keyframe's stored filter marginal (mean and the [core, scales] block of P,
as it was when the keyframe was taken) is the window's prior; see docs/window.md for why the
refined last keyframe then *replaces* the filter's state (:func:`apply_to_filter`).

Measurements (int64 ns stamps):

* IMU samples (``add_imu``): preintegrated between consecutive keyframes (cached per pair, at the
  bias of the earlier keyframe as first taken; later bias changes enter through the Jacobians).
* encoder cumulative nominal distance (``add_encoder``: unwrapped ticks x nominal metres per tick
  x direction): the increment between two keyframes is interpolated linearly between readings;
  sigma = sqrt(2) x ``distance_noise_m`` (the correlation of consecutive increments through their
  shared reading is neglected); Huber-robust beyond ``encoder_huber`` sigma (wheel slip).
* body velocity (visual velocity, wheel odometry): at the nearest keyframe within ``assoc_tol_s``;
  between keyframes through the IMU preintegrated from the earlier keyframe to its time.
* cylinder axis: attached to the nearest keyframe within ``cylinder_tol_s`` (0.1 s: tilt and
  lateral offset change slowly while the crawler moves along the axis; a LiDAR at 10 Hz always
  has a scan that close), else not used (counted in ``unassociated``). A cylinder fit refers to a
  known axis (axis_W, point_W) or to an estimated one (``axis_id``, a variable of the window,
  initialised from its first fit).
* relative pose (ICP increment T_B0B1 in the body frame): both stamps must fall within
  ``assoc_tol_s`` of keyframes (the pipeline takes keyframes at scan times, or chains increments
  between the scans nearest to keyframes).
* non-holonomic constraint at every keyframe (``nonholonomic=True``), sigma from
  ``robot.filter.nonholonomic_sigma_m_s``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fusion.propagation import noise_densities
from fusion.state import Layout, plus, state_minus
from fusion.window.factors import (
    BiasWalkFactor,
    BodyVelocityAtFactor,
    BodyVelocityFactor,
    CylinderAxisFactor,
    CylinderAxisVariableFactor,
    EncoderFactor,
    Factor,
    ImuFactor,
    NonholonomicFactor,
    PriorFactor,
    RelativePoseFactor,
)
from fusion.window.preintegration import preintegrate
from fusion.window.solver import marginal_covariance, solve
from fusion.window.variables import KF_DIM, WindowState
from pipeodo.core.errors import PipeodoError

log = logging.getLogger(__name__)


class WindowError(PipeodoError):
    """A keyframe or measurement given to the window is malformed."""


@dataclass(frozen=True, slots=True)
class Refinement:
    """Result of one refinement: the last keyframe's refined state and its marginal covariance.

    x: nominal state of the last keyframe in the fusion.state layout without clones
    ``[R (9), p, v, b_g, b_a, scales]``; P: (15 + E, 15 + E) covariance over
    ``[dtheta, dp, dv, db_g, db_a, ds]``.
    """

    t_ns: int
    x: np.ndarray
    P: np.ndarray
    cost_before: float
    cost_after: float
    iterations: int
    converged: bool
    n_keyframes: int
    n_factors: int


@dataclass
class _Keyframe:
    t_ns: int
    x: np.ndarray  # core nominal (21 + E) from the filter when taken (the prior if first)
    P: np.ndarray  # (15 + E, 15 + E) filter marginal when taken
    x_lin: np.ndarray  # linearisation point: x, then the last refinement's estimate


class KeyframeWindow:
    def __init__(
        self,
        robot,
        *,
        keyframe_every_s: float = 0.5,
        keyframe_every_m: float | None = None,
        max_keyframes: int = 10,
        max_iterations: int = 10,
        assoc_tol_s: float = 0.02,
        cylinder_tol_s: float = 0.1,
        nonholonomic: bool = True,
        encoder_huber: float | None = 3.0,
    ):
        if max_keyframes < 2:
            raise WindowError(f"max_keyframes: expected >= 2, got {max_keyframes}")
        self.E = len(robot.encoders)
        self.core_nominal = 21 + self.E
        self.core_dim = KF_DIM + self.E
        q = noise_densities(robot.imu)
        self.sigma_g, self.sigma_a, self.sigma_bg, self.sigma_ba = np.sqrt(q)
        self.enc_sigma = [np.sqrt(2.0) * e.distance_noise_m for e in robot.encoders]
        self.enc_index = {e.name: i for i, e in enumerate(robot.encoders)}
        self.nhc_sigma = robot.filter.nonholonomic_sigma_m_s if nonholonomic else None
        self.encoder_huber = encoder_huber
        self.every_s = float(keyframe_every_s)
        self.every_m = keyframe_every_m
        self.max_keyframes = int(max_keyframes)
        self.max_iterations = int(max_iterations)
        self.tol_ns = round(assoc_tol_s * 1e9)
        self.cyl_tol_ns = round(cylinder_tol_s * 1e9)
        self.gap_s = max(5.0 / robot.imu.rate_hz, 0.05)  # as the filter's IMU gap
        self.keyframes: list[_Keyframe] = []
        # IMU ring: preallocated, grown by doubling, compacted when keyframes drop out
        self._it = np.empty(4096, dtype=np.int64)
        self._ig = np.empty((4096, 3))
        self._ia = np.empty((4096, 3))
        self._n = 0
        self._enc: list[list[tuple[int, float]]] = [[] for _ in range(self.E)]
        self._vel: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._rel: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = []
        self._cyl: list[tuple] = []
        self._pre: dict[tuple[int, int], object] = {}
        self.unassociated = 0

    # ------------------------------------------------------------------ input
    def add_imu(self, t_ns, gyro_B, accel_B) -> None:
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        g = np.asarray(gyro_B, dtype=float).reshape(-1, 3)
        a = np.asarray(accel_B, dtype=float).reshape(-1, 3)
        if not (t.shape[0] == g.shape[0] == a.shape[0]):
            raise WindowError(f"IMU samples: expected equal counts of stamps, gyro and accel rows, "
                              f"got {t.shape[0]}, {g.shape[0]}, {a.shape[0]}")
        n, m = self._n, t.shape[0]
        if n + m > self._it.shape[0]:
            cap = max(2 * self._it.shape[0], n + m)
            for name in ("_it", "_ig", "_ia"):
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
                new[:n] = old[:n]
                setattr(self, name, new)
        self._it[n:n + m] = t
        self._ig[n:n + m] = g
        self._ia[n:n + m] = a
        self._n = n + m

    @property
    def _imu_t(self):
        return self._it[: self._n]

    @property
    def _imu_g(self):
        return self._ig[: self._n]

    @property
    def _imu_a(self):
        return self._ia[: self._n]

    def add_encoder(self, t_ns: int, encoder, distance_nominal_m: float) -> None:
        e = self.enc_index.get(encoder, encoder) if isinstance(encoder, str) else int(encoder)
        if not isinstance(e, int) or not 0 <= e < self.E:
            raise WindowError(f"encoder {encoder!r}: expected one of {list(self.enc_index)} or an index < {self.E}")
        self._enc[e].append((int(t_ns), float(distance_nominal_m)))

    def add_body_velocity(self, t_ns: int, v_B, cov) -> None:
        self._vel.append((int(t_ns), np.asarray(v_B, dtype=float).reshape(3),
                          np.asarray(cov, dtype=float).reshape(3, 3)))

    def add_relative_pose(self, t0_ns: int, t1_ns: int, R_B0B1, p_B0B1, cov) -> None:
        if not t1_ns > t0_ns:
            raise WindowError(f"relative pose: expected t1 > t0, got t0={t0_ns} ns, t1={t1_ns} ns")
        self._rel.append((int(t0_ns), int(t1_ns), np.asarray(R_B0B1, dtype=float), np.asarray(p_B0B1, dtype=float),
                          np.asarray(cov, dtype=float)))

    def add_cylinder(self, t_ns: int, axis_B, offset_B, cov, axis_W=None, point_W=None, axis_id: int = 0) -> None:
        """A cylinder fit: pipe axis direction axis_B and the body's offset from it offset_B, cov (4, 4).

        With axis_W, point_W the axis is known (fixed); without, the axis ``axis_id`` (one per
        straight section, held constant over the reference window) is a variable of the window.
        """
        if (axis_W is None) != (point_W is None):
            raise WindowError("cylinder axis: expected both axis_W and point_W (a known axis) "
                              "or neither (an estimated axis)")
        self._cyl.append((int(t_ns), axis_B, offset_B, cov, axis_W, point_W, int(axis_id)))

    def keyframe_due(self, t_ns: int, p_WB=None) -> bool:
        if not self.keyframes:
            return True
        last = self.keyframes[-1]
        if t_ns - last.t_ns >= round(self.every_s * 1e9):
            return True
        if self.every_m is not None and p_WB is not None:
            return float(np.linalg.norm(np.asarray(p_WB) - last.x[9:12])) >= self.every_m
        return False

    def offer_keyframe(self, t_ns: int, x, P, force: bool = False) -> bool:
        """Take (t_ns, x, P) as a keyframe if one is due (or force); returns whether it was taken."""
        x = np.asarray(x, dtype=float)
        P = np.asarray(P, dtype=float)
        if x.shape[0] < self.core_nominal or P.shape[0] < self.core_dim or P.shape[0] != P.shape[1]:
            raise WindowError(
                f"keyframe at {t_ns} ns: expected a nominal state of >= {self.core_nominal} values and a square "
                f"covariance of >= {self.core_dim}, got {x.shape} and {P.shape}"
            )
        if self.keyframes and t_ns <= self.keyframes[-1].t_ns:
            return False
        if not (force or self.keyframe_due(t_ns, x[9:12])):
            return False
        c = self.core_dim
        xc = x[: self.core_nominal].copy()
        self.keyframes.append(_Keyframe(int(t_ns), xc, 0.5 * (P[:c, :c] + P[:c, :c].T), xc.copy()))
        while len(self.keyframes) > self.max_keyframes:
            self.keyframes.pop(0)
        self._prune()
        return True

    def _prune(self) -> None:
        t0 = self.keyframes[0].t_ns
        first = max(int(np.searchsorted(self._imu_t, t0 - 200_000_000)) - 1, 0)
        if first > self._it.shape[0] // 2:  # compact: amortised O(1) per sample
            m = self._n - first
            self._it[:m] = self._it[first:self._n]
            self._ig[:m] = self._ig[first:self._n]
            self._ia[:m] = self._ia[first:self._n]
            self._n = m
        lo = t0 - self.tol_ns
        for e in range(self.E):
            r = self._enc[e]
            i = 0
            while i + 1 < len(r) and r[i + 1][0] <= lo:
                i += 1
            del r[:i]
        self._vel = [m for m in self._vel if m[0] >= lo]
        self._rel = [m for m in self._rel if m[0] >= lo]
        self._cyl = [m for m in self._cyl if m[0] >= t0 - self.cyl_tol_ns]
        ts = {k.t_ns for k in self.keyframes}
        self._pre = {k: v for k, v in self._pre.items() if k[0] in ts and k[1] in ts}

    # ------------------------------------------------------------------ factors
    def _nearest(self, t_ns: int, tol_ns: int | None = None) -> int | None:
        ts = np.array([k.t_ns for k in self.keyframes], dtype=np.int64)
        i = int(np.argmin(np.abs(ts - t_ns)))
        return i if abs(int(ts[i]) - t_ns) <= (self.tol_ns if tol_ns is None else tol_ns) else None

    def _enc_at(self, e: int, t_ns: int) -> float | None:
        r = self._enc[e]
        if not r or t_ns < r[0][0] - self.tol_ns or t_ns > r[-1][0] + self.tol_ns:
            return None
        t = np.array([a for a, _ in r], dtype=np.int64)
        d = np.array([b for _, b in r])
        return float(np.interp(t_ns, t, d))

    def initial_state(self) -> WindowState:
        xs = np.stack([k.x_lin for k in self.keyframes])
        a, c = self._axis_init()
        return WindowState(xs[:, 0:9].reshape(-1, 3, 3).copy(), xs[:, 9:12].copy(), xs[:, 12:15].copy(),
                           xs[:, 15:18].copy(), xs[:, 18:21].copy(), xs[-1, 21:21 + self.E].copy(), a, c)

    def factors(self) -> list[Factor]:
        kfs = self.keyframes
        K = len(kfs)
        self.unassociated = 0  # measurements of this build that no keyframe could take
        out: list[Factor] = [PriorFactor(0, kfs[0].x, kfs[0].P, self.E)]
        ts = self._imu_t.astype(np.float64) * 1e-9
        for i in range(K - 1):
            a, b = kfs[i], kfs[i + 1]
            key = (a.t_ns, b.t_ns)
            pre = self._pre.get(key)
            if pre is None:
                it = self._imu_t
                if it.shape[0] == 0 or it[0] > a.t_ns + self.tol_ns or it[-1] < b.t_ns - self.tol_ns:
                    raise WindowError(f"IMU samples: expected samples covering keyframes {a.t_ns}..{b.t_ns} ns")
                i0 = max(int(np.searchsorted(self._imu_t, a.t_ns)) - 1, 0)
                i1 = min(int(np.searchsorted(self._imu_t, b.t_ns)) + 1, self._imu_t.shape[0])
                gap = float(np.max(np.diff(self._imu_t[i0:i1]))) * 1e-9 if i1 - i0 > 1 else np.inf
                if gap > self.gap_s:
                    raise WindowError(f"IMU samples: expected no gap longer than {self.gap_s:.3f} s between keyframes "
                                      f"{a.t_ns}..{b.t_ns} ns, got {gap:.3f} s")
                pre = preintegrate(ts, self._imu_g, self._imu_a, a.t_ns * 1e-9, b.t_ns * 1e-9, a.x[15:18], a.x[18:21],
                                   self.sigma_g, self.sigma_a)
                self._pre[key] = pre
            out.append(ImuFactor(i, i + 1, pre))
            out.append(BiasWalkFactor(i, i + 1, pre.dt, self.sigma_bg, self.sigma_ba))
            for e in range(self.E):
                da, db = self._enc_at(e, a.t_ns), self._enc_at(e, b.t_ns)
                if da is not None and db is not None:
                    out.append(EncoderFactor(i, i + 1, db - da, self.enc_sigma[e], e, self.E, huber=self.encoder_huber))
        if self.nhc_sigma is not None:
            out += [NonholonomicFactor(k, self.nhc_sigma) for k in range(K)]
        kt = np.array([k.t_ns for k in kfs], dtype=np.int64)
        for t, v, C in self._vel:
            k = self._nearest(t)
            if k is not None:
                out.append(BodyVelocityFactor(k, v, C))
                continue
            i = int(np.searchsorted(kt, t)) - 1
            if i < 0 or i >= K - 1:
                self.unassociated += 1
                continue
            # between keyframes: through the IMU preintegrated from keyframe i to t
            a = kfs[i]
            pre = preintegrate(ts, self._imu_g, self._imu_a, a.t_ns * 1e-9, t * 1e-9, a.x[15:18], a.x[18:21],
                               self.sigma_g, self.sigma_a)
            f = BodyVelocityAtFactor(i, pre, v, C)
            st = self._lin_state_of(i)
            f.set_noise(st)
            out.append(f)
        for t0, t1, R, p, C in self._rel:
            i, j = self._nearest(t0), self._nearest(t1)
            if i is None or j is None or j <= i:
                self.unassociated += 1
                continue
            out.append(RelativePoseFactor(i, j, R, p, C))
        ids = self._axis_ids()
        for t, aB, oB, C, aW, cW, ia in self._cyl:
            k = self._nearest(t, self.cyl_tol_ns)
            if k is None:
                self.unassociated += 1
                continue
            if aW is None:
                out.append(CylinderAxisVariableFactor(k, aB, oB, C, ids[ia]))
            else:
                out.append(CylinderAxisFactor(k, aB, oB, C, aW, cW))
        return out

    def _lin_state_of(self, i: int) -> WindowState:
        """A WindowState whose keyframe i is the current linearisation point (others copies)."""
        x = self.keyframes[i].x_lin
        K = i + 1
        p, v, b_g, b_a = (np.tile(x[a:a + 3], (K, 1)) for a in (9, 12, 15, 18))
        return WindowState(np.tile(x[0:9].reshape(1, 3, 3), (K, 1, 1)), p, v, b_g, b_a, x[21:21 + self.E].copy())

    def _axis_ids(self) -> dict:
        """Estimated axes seen in the window -> contiguous indices, in order of first use."""
        ids: dict = {}
        for t, *_, aW, _, ia in self._cyl:
            if aW is None and ia not in ids and self._nearest(t, self.cyl_tol_ns) is not None:
                ids[ia] = len(ids)
        return ids

    def _axis_init(self):
        """Initial axes from their first fit and the keyframe's current estimate: a = R a_B, c = p - R o_B."""
        ids = self._axis_ids()
        a = np.zeros((len(ids), 3))
        c = np.zeros((len(ids), 3))
        seen = set()
        for t, aB, oB, _, aW, _, ia in self._cyl:
            if aW is None and ia in ids and ia not in seen:
                k = self._nearest(t, self.cyl_tol_ns)
                if k is None:  # this fit is not at a keyframe; a later one of the same axis is
                    continue
                x = self.keyframes[k].x_lin
                R = x[0:9].reshape(3, 3)
                v = R @ np.asarray(aB, dtype=float)
                a[ids[ia]] = v / np.linalg.norm(v)
                c[ids[ia]] = x[9:12] - R @ np.asarray(oB, dtype=float)
                seen.add(ia)
        return a, c

    # ------------------------------------------------------------------ refine
    def refine(self) -> Refinement | None:
        """Refine the window; None while fewer than 2 keyframes are held."""
        if len(self.keyframes) < 2:
            return None
        fs = self.factors()
        st0 = self.initial_state()
        res = solve(fs, st0, max_iterations=self.max_iterations)
        st = res.state
        K = st.n_keyframes
        a0 = KF_DIM * (K - 1)
        P = marginal_covariance(res.H, np.arange(a0, a0 + self.core_dim))
        # refined states become the linearisation points of the next refinement (priors stay)
        for k in range(K):
            self.keyframes[k].x_lin = st.keyframe_vector(k)
        x_last = st.keyframe_vector(K - 1)
        return Refinement(self.keyframes[-1].t_ns, x_last, P, res.cost_initial, res.cost_final, res.iterations,
                          res.converged, K, len(fs))


def apply_to_filter(x, P, refinement: Refinement, layout: Layout):
    """(x_new, P_new) of the filter at refinement.t_ns: the core state and its covariance replaced.

    The core ``[R, p, v, b_g, b_a, scales]`` takes the refined mean and the window's marginal
    covariance. The clones (not in the window) keep their conditional distribution given the
    core: with ``G = P_cx P_xx^-1`` and ``dx = x_new (-) x_old``, ``c += G dx``,
    ``P_cx = G Sigma``, ``P_cc = P_cc - G P_xc + G Sigma G^T`` (exact for a jointly Gaussian state
    whose core marginal changed through information that does not involve the clones).
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    n = layout.dim
    c = KF_DIM + layout.n_encoders
    nn = 21 + layout.n_encoders
    x_ref = x.copy()
    x_ref[:nn] = refinement.x[:nn]
    d = state_minus(x_ref, x, layout)  # clone part 0
    S = refinement.P
    Pn = P.copy()
    if n > c:
        Pxx = P[:c, :c]
        Pcx = P[c:, :c]
        G = np.linalg.solve(Pxx, Pcx.T).T
        d[c:] = G @ d[:c]
        Pn[c:, :c] = G @ S
        Pn[:c, c:] = Pn[c:, :c].T
        Pn[c:, c:] = P[c:, c:] - G @ Pcx.T + G @ S @ G.T
    Pn[:c, :c] = S
    x_new = plus(x, d, layout)
    x_new[:nn] = refinement.x[:nn]  # exact, not through the re-centring
    return x_new, 0.5 * (Pn + Pn.T)
