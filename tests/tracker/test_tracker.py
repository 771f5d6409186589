"""The tracker's life cycle, IDs, bounds, time handling and checkpointing."""

from __future__ import annotations

import numpy as np
import pytest

from services.tracker.core import StaleFrameError, Tracker, TrackerConfig, TrackOutput
from shared.detections import Detections

NS = 1_000_000_000


def step(
    tr: Tracker,
    stamp_ns: int,
    boxes: np.ndarray,
    scores: np.ndarray,
    features: np.ndarray | None = None,
    ego_xy_m: np.ndarray | None = None,
    det_stamps_ns: np.ndarray | None = None,
) -> list[TrackOutput]:
    """One tracker step on these arrays (the detections' times are ``det_stamps_ns``)."""
    return tr.step(stamp_ns, Detections.of(boxes, scores, features, times_ns=det_stamps_ns), ego_xy_m)


def people(t_s: float, n: int = 3) -> np.ndarray:
    """n people walking in parallel lanes 2 m apart at 1.2 m/s."""
    b = np.zeros((n, 7))
    b[:, 0] = 1.2 * t_s
    b[:, 1] = 2.0 * np.arange(n)
    b[:, 2] = 0.9
    b[:, 3:6] = [0.6, 0.7, 1.8]
    return b


def run(tr: Tracker, seconds: float, hz: float, n: int = 3, start_s: float = 0.0) -> list[list]:
    outs = []
    for k in range(int(seconds * hz)):
        t = start_s + k / hz
        outs.append(step(tr, int(t * NS), people(t, n), np.full(n, 0.9)))
    return outs


@pytest.mark.parametrize("hz", [10.0, 5.0, 2.0])
def test_stable_ids_at_any_rate(hz: float) -> None:
    tr = Tracker()
    outs = run(tr, 4.0, hz)
    active = [o for o in outs[-1] if o.state == "active"]
    assert len(active) == 3
    first_ids = {o.id for o in outs[0]}
    assert {o.id for o in active} == first_ids
    v = np.array([o.velocity_mps for o in active])
    assert np.allclose(v[:, 0], 1.2, atol=0.2)


def test_ids_unique_and_never_reused() -> None:
    tr = Tracker()
    seen: set[int] = set()
    for k in range(30):
        t = k * 0.1
        # A new person every frame, each seen once: tracks die and new IDs keep coming.
        b = people(t, 1)
        b[:, 1] += 5.0 * k
        outs = step(tr, int(t * NS), b, np.array([0.9]))
        for o in outs:
            if o.hits == 1 and o.age_s == 0.0:
                assert o.id not in seen
                seen.add(o.id)
    assert len(seen) == 30


def test_candidate_below_f1_threshold_and_death() -> None:
    # Births below the F1 threshold need a birth score under it (the core's 0.5 is above the F1 threshold).
    cfg = TrackerConfig.model_validate({"life": {"birth_min_score": 0.3}})
    tr = Tracker(cfg)
    out = step(tr, 0, people(0.0, 1), np.array([cfg.life.f1_threshold - 0.01]))
    assert out[0].state == "candidate"
    out = step(tr, int(0.1 * NS), people(0.1, 1), np.array([0.95]))
    assert out[0].state == "active"
    # Unmatched: decays, then leaves the live pool within max_coast_s.
    t = 0.1
    while t < 0.1 + cfg.life.max_coast_s + 0.25:
        t += 0.1
        out = step(tr, int(t * NS), np.zeros((0, 7)), np.zeros(0))
    assert out == []


@pytest.mark.parametrize("mode", ["off", "candidates", "all"])
def test_death_on_match(mode: str) -> None:
    """Tracks fed only near-zero scores: matched or not, they die unless the option is off."""
    cfg = TrackerConfig.model_validate({"life": {"death_on_match": mode, "min_hits_active": 1, "birth_min_score": 0.3}})
    # A candidate born at a birth score below the F1 threshold, then matched by clutter-like 0.01 detections.
    tr = Tracker(cfg)
    step(tr, 0, people(0.0, 1), np.array([cfg.life.birth_min_score]))
    for k in range(1, 6):
        out = step(tr, int(0.1 * k * NS), people(0.1 * k, 1), np.array([0.01]))
    assert len(out) == (1 if mode == "off" else 0)
    # A track that was active, then matched by near-zero scores: cut only by "all" (parked in memory).
    tr = Tracker(cfg)
    for k in range(5):
        step(tr, int(0.1 * k * NS), people(0.1 * k, 1), np.array([0.95]))
    for k in range(5, 12):
        out = step(tr, int(0.1 * k * NS), people(0.1 * k, 1), np.array([0.01]))
    if mode == "all":
        assert out == [] and list(tr.state_dict()["in_memory"]) == [True]
    else:
        assert [o.state for o in out] in (["candidate"], ["lost"]) and out[0].since_update_s == 0.0
    # A good detection of the same person later recovers a track at once.
    out = step(tr, int(1.2 * NS), people(1.2, 1), np.array([0.95]))
    assert len([o for o in out if o.since_update_s == 0.0]) == 1


def test_detection_times_reconcile_two_sweeps() -> None:
    """One walker at 1.4 m/s, 5 Hz, seen by two sensors whose sweeps pass it 10 ms and 190 ms after the stamp, in
    turn: with each detection's own time the track stays on the true position at the frame stamp."""
    speed, hz = 1.4, 5.0
    errors: dict[bool, list[float]] = {}
    for use_times in (False, True):
        tr = Tracker()
        err = []
        for k in range(40):
            t = k / hz
            seen = t + (0.01 if k % 2 == 0 else 0.19)
            box = people(0.0, 1)
            box[0, 0] = speed * seen
            stamps = np.array([round(seen * NS)]) if use_times else None
            out = step(tr, round(t * NS), box, np.array([0.9]), det_stamps_ns=stamps)
            if k >= 10:
                err.append(abs(out[0].box[0] - speed * t))
        errors[use_times] = err
    assert np.mean(errors[True]) < 0.03
    assert np.mean(errors[True]) < 0.25 * np.mean(errors[False])
    tr = Tracker()
    with pytest.raises(ValueError, match="times_ns"):
        step(tr, 0, people(0.0, 1), np.array([0.9]), det_stamps_ns=np.array([0, 1]))
    with pytest.raises(ValueError, match="within"):
        step(tr, 0, people(0.0, 1), np.array([0.9]), det_stamps_ns=np.array([10 * NS]))


def test_decay_is_per_second_not_per_frame() -> None:
    scores = []
    for hz in (10.0, 5.0):
        tr = Tracker(TrackerConfig.model_validate({"life": {"max_coast_s": 5.0}}))
        step(tr, 0, people(0.0, 1), np.array([0.95]))
        out = None
        for k in range(1, int(0.4 * hz) + 1):
            out = step(tr, int(k / hz * NS), np.zeros((0, 7)), np.zeros(0))
        assert out
        scores.append(out[0].score)
    assert np.isclose(scores[0], scores[1])


def test_memory_reidentifies_with_features() -> None:
    cfg = TrackerConfig.model_validate({"life": {"memory_max_s": 5.0}})
    tr = Tracker(cfg)
    feats = np.eye(4)[:2]
    for k in range(10):
        t = k * 0.1
        b = people(t, 2)
        step(tr, int(t * NS), b, np.full(2, 0.9), features=feats)
    ids = {o.id for o in step(tr, int(1.0 * NS), people(1.0, 2), np.full(2, 0.9), features=feats)}
    # Person 1 occluded for 1.5 s, then back near where it was last heading.
    for k in range(11, 26):
        t = k * 0.1
        step(tr, int(t * NS), people(t, 2)[:1], np.full(1, 0.9), features=feats[:1])
    assert tr.num_memory >= 1
    t = 2.6
    back = step(tr, int(t * NS), people(1.6, 2), np.full(2, 0.9), features=feats)
    assert {o.id for o in back} == ids


def test_bounded_pools() -> None:
    cfg = TrackerConfig.model_validate({"life": {"max_live_tracks": 20, "memory_max_tracks": 5}})
    tr = Tracker(cfg)
    rng = np.random.default_rng(0)
    for k in range(20):
        b = people(0.0, 50)
        b[:, :2] = rng.uniform(-100, 100, (50, 2))
        step(tr, k * NS // 10, b, np.full(50, 0.9))
        assert tr.num_live <= 20 and tr.num_memory <= 5


def test_state_dict_round_trip_continues_identically() -> None:
    a = Tracker()
    run(a, 1.0, 10.0)
    state = a.state_dict()
    b = Tracker.from_state_dict(state)
    for k in range(10, 20):
        t = k / 10
        oa = step(a, int(t * NS), people(t), np.full(3, 0.9))
        ob = step(b, int(t * NS), people(t), np.full(3, 0.9))
        assert oa == ob
    with pytest.raises(ValueError, match="version"):
        Tracker.from_state_dict({**state, "version": 99})


def test_time_and_input_validation() -> None:
    tr = Tracker()
    step(tr, 10 * NS, people(0.0), np.full(3, 0.5))
    with pytest.raises(StaleFrameError):
        step(tr, 9 * NS, people(0.0), np.full(3, 0.5))
    with pytest.raises(ValueError, match="probabilities"):
        step(tr, 11 * NS, people(0.0), np.full(3, 3.5))
    with pytest.raises(ValueError, match="shape"):
        step(tr, 11 * NS, np.zeros((2, 6)), np.zeros(2))
    bad = people(0.0)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        step(tr, 11 * NS, bad, np.full(3, 0.5))
    # A long gap (sensor outage) is handled in bounded sub-steps.
    out = step(tr, 3600 * NS, people(0.0), np.full(3, 0.9))
    assert len(out) == 3


def test_config_is_frozen_and_strict() -> None:
    with pytest.raises(ValueError):
        TrackerConfig.model_validate({"life": {"no_such_option": 1}})
    cfg = TrackerConfig()
    with pytest.raises(ValueError):
        cfg.life.omega_lpf = 0.3  # type: ignore[misc]


def test_features_may_come_and_go() -> None:
    tr = Tracker()
    step(tr, 0, people(0.0, 2), np.full(2, 0.9))
    step(tr, int(0.1 * NS), people(0.1, 3), np.full(3, 0.9), features=np.eye(3, 8))
    out = step(tr, int(0.2 * NS), people(0.2, 3), np.full(3, 0.9))
    assert len({o.id for o in out}) == 3
    with pytest.raises(ValueError, match="dimension"):
        step(tr, int(0.3 * NS), people(0.3, 3), np.full(3, 0.9), features=np.eye(3, 4))
    out = step(tr, int(0.3 * NS), people(0.3, 3), np.full(3, 0.9), features=np.eye(3, 8))
    assert all(o.state == "active" for o in out)


def test_lpf_and_distance_decay() -> None:
    cfg = TrackerConfig.model_validate(
        {"life": {"score_hits_scale": 0.0, "omega_lpf": 0.7, "max_coast_s": 5.0, "coast_score": "decayed"}}
    )
    tr = Tracker(cfg)
    step(tr, 0, people(0.0, 1), np.array([0.9]))
    out = step(tr, int(0.1 * NS), people(0.1, 1), np.array([0.5]))
    assert out[0].score == pytest.approx(0.7 * 0.9 + 0.3 * 0.5)
    # CDD: the same unmatched track decays faster when the sensor is farther away.
    decayed = []
    for ego in ((0.0, 0.0), (60.0, 0.0)):
        t2 = Tracker(cfg)
        step(t2, 0, people(0.0, 1), np.array([0.9]), ego_xy_m=np.array(ego))
        o = step(t2, int(0.1 * NS), np.zeros((0, 7)), np.zeros(0), ego_xy_m=np.array(ego))
        decayed.append(0.9 - o[0].score)
    life = cfg.life
    assert decayed[0] == pytest.approx(life.decay_per_frame + life.cdd_weight * 0.0 / life.max_range_m, abs=0.02)
    assert decayed[1] > decayed[0]


def test_stage1_threshold_relaxes_for_tracks_without_updates() -> None:
    """A track unseen for 0.8 s whose prediction is 1.2 m off: a strict threshold refuses the match, the relaxed one
    (1 per second beyond 0.1 s) keeps the identity."""
    ids = {}
    for relax in (0.0, 1.0):
        cfg = TrackerConfig.model_validate(
            {"association": {"stage1_min_affinity": -0.2, "stage1_min_affinity_relax_per_s": relax}}
        )
        tr = Tracker(cfg)
        for k in range(5):
            step(tr, int(0.1 * k * NS), people(0.1 * k, 1), np.array([0.9]))
        box = people(1.2, 1)
        box[0, 1] += 1.2  # off the predicted path, inside the gate
        out = step(tr, int(1.2 * NS), box, np.array([0.9]))
        ids[relax] = {o.id for o in out if o.since_update_s == 0.0}
    assert ids[1.0] == {1}
    assert ids[0.0] != {1}


def test_birth_min_score_gates_births_but_not_updates() -> None:
    """Under the core defaults a detection below birth_min_score starts no track, yet still updates one."""
    cfg = TrackerConfig()
    low = cfg.life.birth_min_score - 0.05
    assert step(Tracker(cfg), 0, people(0.0, 1), np.array([low])) == []
    tr = Tracker(cfg)
    first = step(tr, 0, people(0.0, 1), np.array([cfg.life.birth_min_score]))
    assert len(first) == 1
    out = step(tr, int(0.1 * NS), people(0.1, 1), np.array([low]))
    assert [(o.id, o.since_update_s, o.hits) for o in out] == [(first[0].id, 0.0, 2)]


def test_coasting_score_modes() -> None:
    """A coasting track publishes its decayed score, its last update's score, or the blend of both; only the
    published score changes: the life cycle (how long it stays active) follows the decayed score in every mode."""
    states: dict[str, list[str]] = {}
    first: dict[str, float] = {}
    for mode in ("decayed", "last_update", "blend"):
        cfg = TrackerConfig.model_validate(
            {"life": {"coast_score": mode, "coast_score_blend": 0.25, "score_hits_scale": 0.0, "active_coast_s": 1.0}}
        )
        tr = Tracker(cfg)
        for k in range(6):
            out = step(tr, int(0.1 * k * NS), people(0.1 * k, 1), np.array([0.9]))
        updated = out[0].score
        states[mode] = []
        for k in range(6, 14):
            out = step(tr, int(0.1 * k * NS), np.zeros((0, 7)), np.zeros(0))
            states[mode].append(out[0].state if out else "gone")
            if k == 6:
                first[mode] = out[0].score
    life = TrackerConfig().life
    decayed = updated - (life.decay_per_frame + life.cdd_weight * 0.8 / life.max_range_m)  # about 0.8 m from ego
    assert first["decayed"] == pytest.approx(decayed, abs=1e-3)
    assert first["last_update"] == pytest.approx(updated)
    assert first["blend"] == pytest.approx(0.25 * updated + 0.75 * decayed, abs=1e-3)
    assert states["decayed"] == states["last_update"] == states["blend"]
    assert states["decayed"][0] == "active" and "active" not in states["decayed"][-3:]
