"""Motion filters on synthetic constant-acceleration tracks, over every registered filter."""

from __future__ import annotations

import numpy as np
import pytest

from services.tracker.core import FILTERS, FilterConfig, make_filter
from services.tracker.core.filters import (
    IAX,
    IVX,
    IVY,
    FilterState,
    correct_yaw,
    wrap_pi,
)


def _ca_track(n: int, dt: float, rng: np.random.Generator, noise_m: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * dt
    x = 1.0 + 2.0 * t + 0.5 * 0.4 * t**2
    y = -3.0 + 0.5 * t
    z = np.zeros((n, 7))
    z[:, 0] = x + rng.normal(0, noise_m, n)
    z[:, 1] = y + rng.normal(0, noise_m, n)
    z[:, 2] = 0.9
    z[:, 3] = 0.3
    z[:, 4:7] = [0.6, 0.8, 1.7]
    truth = np.stack([2.0 + 0.4 * t, np.full(n, 0.5)], axis=1)
    return z, truth


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_filter_tracks_constant_acceleration(name: str) -> None:
    cfg = FilterConfig(name=name, accel_tau_s=1e6, q_jerk_mps3=0.5)
    f = make_filter(cfg)
    rng = np.random.default_rng(1)
    z, truth = _ca_track(80, 0.1, rng, 0.05)
    st = f.initiate(z[:1])
    for k in range(1, z.shape[0]):
        st = f.predict(st, 0.1)
        st = f.update(st, z[k : k + 1], np.array([0.9]))
    assert abs(st.x[0, IVX] - truth[-1, 0]) < 0.3
    assert abs(st.x[0, IVY] - truth[-1, 1]) < 0.3
    assert abs(st.x[0, IAX] - 0.4) < 0.4
    assert np.all(np.linalg.eigvalsh(st.p) > 0)


def test_ukf_matches_kf_on_linear_model() -> None:
    rng = np.random.default_rng(2)
    z, _ = _ca_track(20, 0.1, rng, 0.1)
    kf, ukf = make_filter(FilterConfig(name="kf")), make_filter(FilterConfig(name="ukf"))
    a, b = kf.initiate(z[:1]), ukf.initiate(z[:1])
    for k in range(1, 20):
        a = kf.update(kf.predict(a, 0.1), z[k : k + 1], np.ones(1))
        b = ukf.update(ukf.predict(b, 0.1), z[k : k + 1], np.ones(1))
    assert np.allclose(a.x, b.x, atol=1e-6)
    assert np.allclose(a.p, b.p, atol=1e-6)


def test_dukf_adaptive_r_stays_spd_and_bounded() -> None:
    cfg = FilterConfig(name="dukf")
    f = make_filter(cfg)
    rng = np.random.default_rng(3)
    st = f.initiate(np.tile([[0, 0, 0.9, 0.0, 0.6, 0.8, 1.7]], (5, 1)))
    r_init = np.diag(f.initiate(np.zeros((1, 7))).r[0])
    for _ in range(50):
        st = f.predict(st, 0.1)
        # Wild innovations alternating with perfect ones drive nu nu^T - S indefinite.
        z = st.x[:, [0, 1, 2, 3, 8, 9, 10]] + rng.normal(0, 3.0, (5, 7)) * rng.integers(0, 2, (5, 1))
        st = f.update(st, z, rng.uniform(0.01, 1.0, 5))
        eig = np.linalg.eigvalsh(st.r)
        assert np.all(eig > 0)
        assert np.all(np.isfinite(st.x))
    # Per dimension the adapted variance stays within [floor, ceiling] x R_init.
    d = np.diagonal(st.r, axis1=1, axis2=2)
    assert np.all(d >= cfg.dukf_r_floor * r_init - 1e-12)
    assert np.all(d <= cfg.dukf_r_ceiling * r_init + 1e-12)


def test_long_dt_is_split_into_bounded_substeps() -> None:
    cfg = FilterConfig(name="kf", accel_tau_s=1e6, max_substep_s=0.1, max_substeps=5)
    f = make_filter(cfg)
    st = f.initiate(np.zeros((1, 7)))
    st.x[0, IVX] = 1.0
    one = f.predict(FilterState(st.x.copy(), st.p.copy(), st.r.copy()), 0.4)
    steps = FilterState(st.x.copy(), st.p.copy(), st.r.copy())
    for _ in range(4):
        steps = f.predict(steps, 0.1)
    assert np.allclose(one.x, steps.x) and np.allclose(one.p, steps.p)
    far = f.predict(FilterState(st.x.copy(), st.p.copy(), st.r.copy()), 100.0)
    assert np.isclose(far.x[0, 0], 100.0)  # constant velocity is exact whatever the sub-step


def test_yaw_correction_by_pi() -> None:
    pred = np.array([0.0, 0.0, 3.0, -3.0])
    obs = np.array([np.pi - 0.1, 0.2, -3.0, 3.0])
    c = correct_yaw(obs, pred)
    assert np.all(np.abs(c - pred) <= np.pi / 2 + 1e-9)
    assert np.allclose(wrap_pi(c[0] - obs[0] + np.pi), 0.0, atol=1e-9) or np.isclose(abs(wrap_pi(c[0] - obs[0])), np.pi)
    assert np.isclose(c[1], 0.2)


def test_unknown_filter_lists_names() -> None:
    with pytest.raises(ValueError, match="dukf"):
        make_filter(FilterConfig(name="nope"))
