"""The tracker core's outputs as the published ``Track`` messages (shared by the service and the offline run)."""

from __future__ import annotations

from services.tracker.core import TrackOutput
from shared.messages import Track, TrackState


def track_message(output: TrackOutput, sensors: list[str]) -> Track:
    """The ``Track`` of one tracker output, with the sensors that saw it in the last update.

    Raises:
        pydantic.ValidationError: for a track the contract refuses (e.g. a diverged filter state with NaN):
            such a track must be left out of the frame, never published.
    """
    return Track(
        id=output.id,
        state=TrackState(output.state),
        box=output.box,
        velocity_mps=output.velocity_mps,
        acceleration_mps2=output.acceleration_mps2,
        score=output.score,
        age_s=max(0.0, output.age_s),
        hits=output.hits,
        since_update_s=max(0.0, output.since_update_s),
        sensors=sensors,
    )
