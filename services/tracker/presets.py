"""Named sets of tracker core options for the tracker service (``tracker_preset``), and how they merge.

The core defaults (:class:`~services.tracker.core.TrackerConfig`) are tuned on KITTI (a car-mounted HDL-64E and
PointRCNN detections). The ``indoor`` preset is tuned on the simulated QT128 office scenes (seeds 1-2 and
11-14; checked on unseen seeds and the lobby, see docs/scenes.md) with the geometric detector, whose boxes are
noisier and whose static false positives (furniture that looks like a standing person) are short-lived or flicker:

* ``life.min_hits_active = 3``: a track is published as active after three matched detections (0.3 s at 10 Hz);
  flickering false positives never get there, and duplicate boxes of one person die as candidates.
* ``association.priority_min_hits = 3``: established tracks are assigned first, so a young duplicate track next to a
  person cannot steal that person's detection (most identity switches in side-by-side groups).
* ``life.f1_threshold = 0.45``: the smoothed score needed to be active; the geometric detector's scores on people
  are high, on furniture low-to-middling.
* ``association.stage1_min_affinity = -0.2``: a match must overlap a little. With the core's -0.9 the
  maximum-weight assignment gains from pairing as many tracks as it can, so when two side-by-side people give one
  merged box, one track takes it and its neighbour's track jumps to a clutter box (an identity switch and, at a
  door, a lost line crossing). ``stage1_min_affinity_relax_per_s = 1.0`` brings it back towards the core value for
  tracks that went without an update (coasting, or every track after a restart), whose predictions are less precise.
* ``life.death_on_match = "all"``: a track whose smoothed score stays below the death threshold leaves the live
  pool (to memory when it was active) even while matched: tracks living on zero-score clutter (a wall, a door
  frame) could otherwise glide along it for seconds and later take a person, with a false crossing on the way.
* ``association.feature_momentum = 0.5`` and ``omega_affinity = 0.9``: the geometric re-ID descriptor changes with
  the view (a person walking past a sensor), so a track's appearance follows its recent detections, and it weighs
  a tenth of the stage-1 affinity (identity switches in groups halve; HOTA +2 on the tuning seeds).

* ``life.birth_min_score = 0.3``: detections from 0.3 up start a track, the value the scene figures were measured
  with. The core's 0.5 is tuned on KITTI, where PointRCNN's unmatched sub-0.5 detections are mostly clutter (the cut
  raises sAMOTA and MOTA on the tuning and the held-out sequences); indoors, clutter is handled by
  ``min_hits_active`` and ``f1_threshold`` above, and 0.5 has not been measured on the scenes.

* ``life.active_coast_s = 0.25`` and ``life.coast_score = "decayed"``: coasting tracks are published for 0.25 s
  with their decayed score, the coasting the scene figures were measured with. The core's longer coasting with a
  blended score (0.45 s) is tuned on KITTI and has not been measured on the scenes.

``core`` is the core defaults unchanged (use it for KITTI-like outdoor data).
"""

from __future__ import annotations

from typing import Any

from shared.config import deep_merge

TRACKER_PRESETS: dict[str, dict[str, Any]] = {
    "core": {},
    "indoor": {
        "association": {
            "priority_min_hits": 3,
            "feature_momentum": 0.5,
            "omega_affinity": 0.9,
            "stage1_min_affinity": -0.2,
            "stage1_min_affinity_relax_per_s": 1.0,
        },
        "life": {
            "min_hits_active": 3,
            "f1_threshold": 0.45,
            "death_on_match": "all",
            "birth_min_score": 0.3,
            "active_coast_s": 0.25,
            "coast_score": "decayed",
        },
    },
}


def preset_options(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The tracker core options of preset ``name`` with ``overrides`` merged on top.

    Raises:
        ValueError: for an unknown preset, listing the valid names.
    """
    if name not in TRACKER_PRESETS:
        raise ValueError(f"unknown tracker preset {name!r}; valid: {', '.join(sorted(TRACKER_PRESETS))}")
    return deep_merge(TRACKER_PRESETS[name], overrides or {})
