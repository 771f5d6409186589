"""The SpbTrack tracker core (pure: numpy and scipy only, no transport or metrics imports)."""

from services.tracker.core.config import AssociationConfig, FilterConfig, LifeCycleConfig, TrackerConfig
from services.tracker.core.filters import FILTERS, MotionFilter, make_filter
from services.tracker.core.tracker import StaleFrameError, Tracker, TrackOutput

__all__ = [
    "FILTERS",
    "AssociationConfig",
    "FilterConfig",
    "LifeCycleConfig",
    "MotionFilter",
    "StaleFrameError",
    "TrackOutput",
    "Tracker",
    "TrackerConfig",
    "make_filter",
]
