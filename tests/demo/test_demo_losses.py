"""The demo's losses per stage, built from the services' Health messages, and the summary's warning."""

from __future__ import annotations

from services.demo.cli import format_losses
from services.demo.pipeline import degraded_services, stage_losses
from shared.codec import decode, encode
from shared.messages import Health, HealthStatus


def _health(service: str, instance: str, stamp_ns: int, drops: dict[str, int], **kw: object) -> Health:
    h = Health(
        site="office",
        service=service,
        instance=instance,
        status=kw.pop("status", HealthStatus.OK),
        stamp_ns=stamp_ns,
        drops=drops,
        **kw,  # type: ignore[arg-type]
    )
    return decode(encode(h), Health)  # as received from the bus


def test_losses_sum_each_instance_latest_totals_per_stage() -> None:
    healths = [
        _health("detector", "det-0", 1, {"skipped": 3, "decode": 0}),
        _health("detector", "det-0", 2, {"skipped": 5, "decode": 0}),
        _health("detector", "det-1", 2, {"skipped": 2, "detect": 1}),
        _health("tracker", "trk", 2, {"late": 4, "queue": 0}),
        _health("ingestor", "ing", 2, {"lidar1.bad_packet": 7}),
        _health("dashboard", "dash", 2, {"decode": 9}),
    ]
    losses = stage_losses(healths)
    assert losses == {
        "ingest": {"lidar1.bad_packet": 7},
        "detect": {"skipped": 7, "detect": 1},
        "track": {"late": 4},
        "count": {},
    }
    text = format_losses(losses, {"frames_total": 600, "frames_evaluated": 590})
    assert "detect       8  (detect 1, skipped 7)" in text
    assert "count        0" in text
    assert "WARNING: the accuracy figures above are affected" in text
    assert "detect (8), track (4)" in text and "the ingest dropped 7 inputs" in text
    assert "10 of 600 frames" not in text  # 590 of 600 is within the tolerated fraction


def test_no_loss_no_warning_and_missing_frames_warn() -> None:
    healths = [_health(s, "a", 1, {"late": 0}) for s in ("ingestor", "detector", "tracker", "counting")]
    losses = stage_losses(healths)
    assert all(v == {} for v in losses.values())
    assert "WARNING" not in format_losses(losses, {"frames_total": 600, "frames_evaluated": 599})
    text = format_losses(losses, {"frames_total": 600, "frames_evaluated": 424})
    assert "WARNING" in text and "176 of 600 frames of the scene have no published tracks" in text


def test_degraded_reason_is_reported() -> None:
    healths = [
        _health("tracker", "trk", 1, {}, status=HealthStatus.DEGRADED, detail="late drops 9 % in 10 s"),
        _health("detector", "det-0", 1, {}),
    ]
    degraded = degraded_services(healths)
    assert degraded == {"tracker/trk": "late drops 9 % in 10 s"}
    text = format_losses(stage_losses(healths), None, degraded)
    assert "WARNING: the outputs are incomplete" in text and "tracker/trk (late drops 9 % in 10 s)" in text
