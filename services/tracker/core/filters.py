"""Motion filters over the 11-D constant-acceleration state, vectorised over tracks.

State (per track): ``[x, y, z, theta, vx, vy, ax, ay, w, l, h]`` (metres, radians, m/s, m/s^2).
Measurement: ``[x, y, z, theta, w, l, h]`` taken from a box ``(x, y, z, l, w, h, yaw)``.

The motion model moves x and y with constant acceleration (the acceleration optionally relaxing towards zero
with time constant ``accel_tau_s``); z, theta and the size are random walks. The heading never drives the
position. Every filter takes ``(N, 11)`` means and ``(N, 11, 11)`` covariances and works on all tracks at once.

* ``kf``: the linear Kalman filter.
* ``ukf``: the unscented filter (sigma points, weights from alpha/beta/kappa). The CA model and the box
  measurement are linear, so the unscented transform is exact here and the UKF agrees with the KF to rounding;
  it is the base of the D-UKF.
* ``dukf``: the dynamic UKF: the measurement noise adapts to the innovation (Sage-Husa form with forgetting
  factor) and is scaled by 1 / confidence; the adapted R is projected back to symmetric positive definite by an
  eigenvalue floor and ceiling (relative to the initial R, per dimension) so that it can never diverge.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from services.tracker.core.config import FilterConfig
from shared.registry import Registry

FloatArray = npt.NDArray[np.float64]

STATE_DIM = 11
MEAS_DIM = 7
IX, IY, IZ, ITH, IVX, IVY, IAX, IAY, IW, IL, IH = range(STATE_DIM)
# Measurement component k observes state index MEAS_INDEX[k].
MEAS_INDEX = np.array([IX, IY, IZ, ITH, IW, IL, IH])
_H = np.zeros((MEAS_DIM, STATE_DIM))
_H[np.arange(MEAS_DIM), MEAS_INDEX] = 1.0


def wrap_pi(a: FloatArray) -> FloatArray:
    """Wrap angles to (-pi, pi]."""
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def boxes_to_measurements(boxes: FloatArray) -> FloatArray:
    """(M, 7) boxes ``(x, y, z, l, w, h, yaw)`` -> (M, 7) measurements ``(x, y, z, theta, w, l, h)``."""
    return np.asarray(boxes, dtype=np.float64)[:, [0, 1, 2, 6, 4, 3, 5]]


def states_to_boxes(x: FloatArray) -> FloatArray:
    """(N, 11) states -> (N, 7) boxes ``(x, y, z, l, w, h, yaw)`` with yaw wrapped to (-pi, pi]."""
    b = x[:, [IX, IY, IZ, IL, IW, IH, ITH]].copy()
    b[:, 6] = wrap_pi(b[:, 6])
    return b


def correct_yaw(z_yaw: FloatArray, pred_yaw: FloatArray) -> FloatArray:
    """Flip observed headings by pi where they differ from the prediction by more than 90 degrees.

    Returns the corrected heading expressed within pi of the prediction (so the innovation is small).
    """
    d = wrap_pi(z_yaw - pred_yaw)
    d = np.where(d > np.pi / 2, d - np.pi, d)
    d = np.where(d < -np.pi / 2, d + np.pi, d)
    return pred_yaw + d


@dataclass
class FilterState:
    """Means, covariances and per-track adaptive measurement noise of N tracks."""

    x: FloatArray  # (N, 11)
    p: FloatArray  # (N, 11, 11)
    r: FloatArray  # (N, 7, 7) measurement noise currently in use (the D-UKF adapts it)


class MotionFilter(Protocol):
    """A vectorised filter over the CA state."""

    name: str

    def initiate(self, z: FloatArray) -> FilterState:
        """New tracks from (K, 7) measurements."""
        ...

    def predict(self, state: FilterState, dt_s: float) -> FilterState:
        """Predict every track by ``dt_s`` seconds (split into bounded sub-steps)."""
        ...

    def update(self, state: FilterState, z: FloatArray, confidence: FloatArray) -> FilterState:
        """Update (K) tracks with (K, 7) measurements (heading already corrected) and (K,) confidences."""
        ...


class _Base:
    name = "base"

    def __init__(self, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self.r_init = np.diag(
            np.array(
                [
                    cfg.r_pos_m,
                    cfg.r_pos_m,
                    cfg.r_pos_m,
                    cfg.r_yaw_rad,
                    cfg.r_size_m,
                    cfg.r_size_m,
                    cfg.r_size_m,
                ]
            )
            ** 2
        )
        self._fq_cache: dict[float, tuple[FloatArray, FloatArray]] = {}

    def transition(self, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Transition matrix F and process noise Q for one step of ``dt_s`` seconds."""
        key = round(dt_s, 9)
        cached = self._fq_cache.get(key)
        if cached is not None:
            return cached
        c = self.cfg
        f = np.eye(STATE_DIM)
        decay = math.exp(-dt_s / c.accel_tau_s)
        for ip, iv, ia in ((IX, IVX, IAX), (IY, IVY, IAY)):
            f[ip, iv] = dt_s
            f[ip, ia] = 0.5 * dt_s * dt_s
            f[iv, ia] = dt_s
            f[ia, ia] = decay
        q = np.zeros((STATE_DIM, STATE_DIM))
        t = dt_s
        blk = c.q_jerk_mps3 * np.array(
            [[t**5 / 20, t**4 / 8, t**3 / 6], [t**4 / 8, t**3 / 3, t**2 / 2], [t**3 / 6, t**2 / 2, t]]
        )
        for idx in ((IX, IVX, IAX), (IY, IVY, IAY)):
            q[np.ix_(idx, idx)] = blk
        q[IZ, IZ] = c.q_z_m**2 * t
        q[ITH, ITH] = c.q_yaw_rad**2 * t
        for i in (IW, IL, IH):
            q[i, i] = c.q_size_m**2 * t
        if len(self._fq_cache) > 64:  # bounded: dt values are few in practice
            self._fq_cache.clear()
        self._fq_cache[key] = (f, q)
        return f, q

    def _substeps(self, dt_s: float) -> tuple[int, float]:
        if dt_s <= 0:
            return 0, 0.0
        n = min(self.cfg.max_substeps, max(1, math.ceil(dt_s / self.cfg.max_substep_s - 1e-9)))
        return n, dt_s / n

    def initiate(self, z: FloatArray) -> FilterState:
        """New tracks at the measured box with zero velocity and acceleration."""
        k = z.shape[0]
        x = np.zeros((k, STATE_DIM))
        x[:, MEAS_INDEX] = z
        p0 = np.zeros(STATE_DIM)
        p0[MEAS_INDEX] = np.diag(self.r_init)
        p0[[IVX, IVY]] = self.cfg.p0_vel_mps**2
        p0[[IAX, IAY]] = self.cfg.p0_acc_mps2**2
        p = np.broadcast_to(np.diag(p0), (k, STATE_DIM, STATE_DIM)).copy()
        r = np.broadcast_to(self.r_init, (k, MEAS_DIM, MEAS_DIM)).copy()
        return FilterState(x, p, r)


class KalmanFilter(_Base):
    """Linear Kalman filter on the CA model with a fixed measurement noise."""

    name = "kf"

    def predict(self, state: FilterState, dt_s: float) -> FilterState:
        """Predict all tracks by ``dt_s`` seconds."""
        n, sub = self._substeps(dt_s)
        x, p = state.x, state.p
        if n and x.shape[0]:
            f, q = self.transition(sub)
            for _ in range(n):
                x = x @ f.T
                p = f @ p @ f.T + q
        return FilterState(x, p, state.r)

    def update(self, state: FilterState, z: FloatArray, confidence: FloatArray) -> FilterState:
        """Standard KF update with the initial R (confidence unused)."""
        x, p, r = state.x, state.p, state.r
        zh = x[:, MEAS_INDEX]
        nu = z - zh
        nu[:, 3] = wrap_pi(nu[:, 3])
        pzz = p[:, MEAS_INDEX][:, :, MEAS_INDEX]
        pxz = p[:, :, MEAS_INDEX]
        return _apply_gain(x, p, r, nu, pzz, pxz, r)


def _apply_gain(
    x: FloatArray,
    p: FloatArray,
    r_state: FloatArray,
    nu: FloatArray,
    pzz: FloatArray,
    pxz: FloatArray,
    r: FloatArray,
) -> FilterState:
    s = pzz + r
    s = 0.5 * (s + np.swapaxes(s, 1, 2))
    gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(pxz, 1, 2)), 1, 2)  # (K, 11, 7)
    x_new = x + np.einsum("kij,kj->ki", gain, nu)
    x_new[:, ITH] = wrap_pi(x_new[:, ITH])
    p_new = p - gain @ s @ np.swapaxes(gain, 1, 2)
    p_new = 0.5 * (p_new + np.swapaxes(p_new, 1, 2))
    return FilterState(x_new, p_new, r_state)


class UnscentedKalmanFilter(_Base):
    """Unscented Kalman filter with scaled sigma points."""

    name = "ukf"

    def __init__(self, cfg: FilterConfig) -> None:
        super().__init__(cfg)
        n = STATE_DIM
        lam = cfg.ukf_alpha**2 * (n + cfg.ukf_kappa) - n
        if n + lam <= 0:
            raise ValueError("ukf_alpha and ukf_kappa give n + lambda <= 0; raise kappa")
        self.gamma = math.sqrt(n + lam)
        wm = np.full(2 * n + 1, 0.5 / (n + lam))
        wc = wm.copy()
        wm[0] = lam / (n + lam)
        wc[0] = lam / (n + lam) + (1 - cfg.ukf_alpha**2 + cfg.ukf_beta)
        self.wm, self.wc = wm, wc

    def sigma_points(self, x: FloatArray, p: FloatArray) -> FloatArray:
        """(N, 2n + 1, 11) sigma points."""
        n = STATE_DIM
        jitter = 1e-9 * np.eye(n)
        try:
            c = np.linalg.cholesky(p + jitter)
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(0.5 * (p + np.swapaxes(p, 1, 2)))
            c = v * np.sqrt(np.maximum(w, 1e-12))[:, None, :]
        d = self.gamma * np.swapaxes(c, 1, 2)  # rows are the scaled square-root columns
        return np.concatenate([x[:, None, :], x[:, None, :] + d, x[:, None, :] - d], axis=1)

    def _moments(self, sig: FloatArray) -> tuple[FloatArray, FloatArray]:
        mean = np.einsum("i,kid->kd", self.wm, sig)
        dev = sig - mean[:, None, :]
        cov = np.einsum("i,kid,kie->kde", self.wc, dev, dev)
        return mean, cov

    def predict(self, state: FilterState, dt_s: float) -> FilterState:
        """Unscented prediction (sigma points through the CA model) in bounded sub-steps."""
        n, sub = self._substeps(dt_s)
        x, p = state.x, state.p
        if n and x.shape[0]:
            f, q = self.transition(sub)
            for _ in range(n):
                sig = self.sigma_points(x, p) @ f.T
                x, p = self._moments(sig)
                p = p + q
                p = 0.5 * (p + np.swapaxes(p, 1, 2))
        return FilterState(x, p, state.r)

    def _measurement_moments(self, state: FilterState) -> tuple[FloatArray, FloatArray, FloatArray]:
        sig = self.sigma_points(state.x, state.p)
        gam = sig[:, :, MEAS_INDEX]
        zh = np.einsum("i,kid->kd", self.wm, gam)
        dz = gam - zh[:, None, :]
        dx = sig - state.x[:, None, :]
        pzz = np.einsum("i,kid,kie->kde", self.wc, dz, dz)
        pxz = np.einsum("i,kid,kie->kde", self.wc, dx, dz)
        return zh, pzz, pxz

    def update(self, state: FilterState, z: FloatArray, confidence: FloatArray) -> FilterState:
        """Unscented update with the initial R (confidence unused)."""
        zh, pzz, pxz = self._measurement_moments(state)
        nu = z - zh
        nu[:, 3] = wrap_pi(nu[:, 3])
        return _apply_gain(state.x, state.p, state.r, nu, pzz, pxz, state.r)


class DynamicUnscentedKalmanFilter(UnscentedKalmanFilter):
    """D-UKF: the UKF with a measurement noise adapted to innovations and scaled by 1 / confidence."""

    name = "dukf"

    def __init__(self, cfg: FilterConfig) -> None:
        super().__init__(cfg)
        sd = np.sqrt(np.diag(self.r_init))
        self._white = 1.0 / sd  # whitening by R_init^(-1/2) (diagonal)
        self._unwhite = sd

    def project_spd(self, r: FloatArray) -> FloatArray:
        """Project (K, 7, 7) matrices to SPD: eigenvalues of ``R_init^-1/2 R R_init^-1/2`` clipped to
        ``[dukf_r_floor, dukf_r_ceiling]``."""
        rw = r * self._white[None, :, None] * self._white[None, None, :]
        rw = 0.5 * (rw + np.swapaxes(rw, 1, 2))
        w, v = np.linalg.eigh(rw)
        w = np.clip(w, self.cfg.dukf_r_floor, self.cfg.dukf_r_ceiling)
        rw = (v * w[:, None, :]) @ np.swapaxes(v, 1, 2)
        return rw * self._unwhite[None, :, None] * self._unwhite[None, None, :]

    def update(self, state: FilterState, z: FloatArray, confidence: FloatArray) -> FilterState:
        """Adapt R with forgetting factor alpha, scale by 1 / confidence, then the unscented update.

        ``R_k = (1 - alpha) R_{k-1} + alpha (nu nu^T - P_zz)``, projected to SPD; the gain uses
        ``R_k / confidence`` (the 1 / confidence factor is not fed back into the recursion, where it would compound
        every frame and diverge for confidence < 1 - alpha).
        """
        zh, pzz, pxz = self._measurement_moments(state)
        nu = z - zh
        nu[:, 3] = wrap_pi(nu[:, 3])
        a = self.cfg.dukf_forgetting
        r_new = (1 - a) * state.r + a * (nu[:, :, None] * nu[:, None, :] - pzz)
        r_new = self.project_spd(r_new)
        conf = np.clip(np.asarray(confidence, dtype=np.float64), self.cfg.dukf_min_confidence, 1.0)
        r_used = r_new / conf[:, None, None]
        return _apply_gain(state.x, state.p, r_new, nu, pzz, pxz, r_used)


#: Motion filters by name (``FilterConfig.name``); register a new one here.
FILTERS: Registry[Callable[[FilterConfig], MotionFilter]] = Registry("motion filter")
for _cls in (KalmanFilter, UnscentedKalmanFilter, DynamicUnscentedKalmanFilter):
    FILTERS.register(_cls.name, _cls)


def make_filter(cfg: FilterConfig) -> MotionFilter:
    """The motion filter named by ``cfg.name``; raises ``ValueError`` listing the valid names."""
    return FILTERS.get(cfg.name)(cfg)
