"""The tracker core's outputs as the published ``Track`` messages (shared by the service and the offline run)."""

from __future__ import annotations

import math
from typing import Any

from services.tracker.core import TrackOutput
from shared.messages import Track, TrackState

_STATES = {s.value: s for s in TrackState}


def _finite(values: tuple[float, ...], n: int) -> bool:
    return len(values) == n and all(type(v) is float and math.isfinite(v) for v in values)


def _in_contract(output: TrackOutput, age_s: float, since_s: float, sensors: list[str]) -> bool:
    """Whether every value is a plain int / finite float inside the ``Track`` contract's ranges (what its
    validation would keep unchanged)."""
    return (
        type(output.id) is int
        and output.id >= 0
        and type(output.hits) is int
        and output.hits >= 0
        and type(output.score) is float
        and 0.0 <= output.score <= 1.0
        and type(age_s) is float
        and math.isfinite(age_s)
        and type(since_s) is float
        and math.isfinite(since_s)
        and _finite(output.box, 7)
        and _finite(output.velocity_mps, 2)
        and _finite(output.acceleration_mps2, 2)
        and all(type(s) is str for s in sensors)
    )


def track_message(output: TrackOutput, sensors: list[str]) -> Track:
    """The ``Track`` of one tracker output, with the sensors that saw it in the last update.

    The tracker's own output is checked here and, when every value is one the contract keeps as it is, built
    without running the model's validation again (the same values, a fraction of the cost); anything else goes
    through the validating constructor, which keeps or refuses it as the contract says.

    Raises:
        pydantic.ValidationError: for a track the contract refuses (e.g. a diverged filter state with NaN):
            such a track must be left out of the frame, never published.
    """
    age_s = max(0.0, output.age_s)
    since_s = max(0.0, output.since_update_s)
    state = _STATES.get(output.state)
    fields: dict[str, Any] = {
        "id": output.id,
        "box": output.box,
        "velocity_mps": output.velocity_mps,
        "acceleration_mps2": output.acceleration_mps2,
        "score": output.score,
        "age_s": age_s,
        "hits": output.hits,
        "since_update_s": since_s,
    }
    if state is not None and _in_contract(output, age_s, since_s, sensors):
        return Track.model_construct(state=state, sensors=list(sensors), **fields)
    return Track(state=TrackState(output.state), sensors=sensors, **fields)
