"""Scoring the people a run shows against labels: KITTI tracking labels or a generated scene's ground truth.

The demo's "people in view" are the **confirmed** tracks (state ``active``) whose score is at or above the output
threshold (:func:`shown_people`). Each frame they are matched one to one (Hungarian, BEV centre distance up to
``match_distance_m``) with the labelled people of the same frame, and the counts add up to a precision, a recall
and how often the number shown is within a tolerance of the number labelled (:class:`PeopleTally`).

KITTI labels exist only inside the camera's field of view, so a KITTI run is scored there
(:class:`KittiTruth`): a track counts as shown when its box overlaps the image of camera 2 (its projected corners
with the calibration's ``P2``, the centre in front of the camera); labelled people are every ``Pedestrian``,
``Person``, ``Person_sitting`` and ``Cyclist`` row of the frame (a cyclist is a person on a bicycle). A shown track
left unmatched whose projected centre falls in a ``DontCare`` region (an unlabelled area, KITTI's convention) is
not scored (neither a match nor a false positive), though it still counts in the number on screen.

The KITTI figures are also split by kind (:data:`KIND_OF`): ``pedestrian`` (``Pedestrian``, ``Person``,
``Person_sitting``) and ``cyclist``. A sequence may label far more of one kind than the other (KITTI tracking
sequence 0000: 154 cyclist boxes, 22 pedestrian boxes), so the overall recall alone can hide which kind is found.
Only recall splits by kind: the matching ignores kinds (a shown track matches the nearest labelled person of
either kind), and a false positive matches nobody, so it has no kind and precision stays one overall figure.

A generated scene (:class:`SceneTruth`) is scored over the whole site, and people with fewer than ``min_points``
returns (out of view or hidden) are ignored as in :mod:`services.demo.scene_eval`: a track on one is neither a
match nor a false positive. Its people have no kinds, so its figures are not split.

Pure: no Zenoh, no processes; the demo feeds it the frames it received.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from services.simulator.groundtruth import GroundTruth
from shared.kitti.detect_eval import in_camera_fov
from shared.kitti.io import Calibration, read_calibration
from shared.kitti.sequence import camera_box_to_lidar
from shared.messages import Track, TrackFrame, TrackState

F64 = npt.NDArray[np.float64]

#: KITTI label types that are people.
PERSON_KINDS: tuple[str, ...] = ("Pedestrian", "Person", "Person_sitting", "Cyclist")
#: The kinds the KITTI figures are split by, in report order.
KINDS: tuple[str, ...] = ("pedestrian", "cyclist")
#: The kind of each KITTI person label type (every type of :data:`PERSON_KINDS`).
KIND_OF: Mapping[str, str] = MappingProxyType(
    {"Pedestrian": "pedestrian", "Person": "pedestrian", "Person_sitting": "pedestrian", "Cyclist": "cyclist"}
)
#: Image size of KITTI's camera 2 (width, height), pixels: the labelled field of view.
KITTI_IMAGE_WH: tuple[int, int] = (1242, 375)
#: A shown track within this BEV centre distance of a labelled KITTI person can match it, metres (real boxes of a
#: cyclist or a partly hidden person are coarser than a generated scene's).
KITTI_MATCH_DISTANCE_M = 1.0
#: The same for a generated scene, metres (as :data:`services.demo.scene_eval.CENTRE_DISTANCE_M`).
SCENE_MATCH_DISTANCE_M = 0.5
#: "Within" tolerance of the count of people shown against the count labelled.
COUNT_TOLERANCE = 2


class LabelError(ValueError):
    """A label or calibration file that cannot be read."""


def shown_people(tracks: Iterable[Track], min_score: float = 0.0) -> list[Track]:
    """The tracks counted as people in view: confirmed (``active``) with a score at or above ``min_score``."""
    return [t for t in tracks if t.state == TrackState.ACTIVE and t.score >= min_score]


def match_pairs(
    truth_xy: npt.ArrayLike, shown_xy: npt.ArrayLike, max_distance_m: float
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Which truth centres ``(M, 2)`` and which shown centres ``(N, 2)`` are matched one to one (Hungarian on BEV
    distance, pairs at most ``max_distance_m`` apart; the most matches, then the smallest total distance).

    Returns:
        ``(M,)`` and ``(N,)`` booleans, with as many True in each.
    """
    a = np.asarray(truth_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(shown_xy, dtype=np.float64).reshape(-1, 2)
    truth_hit = np.zeros(len(a), dtype=bool)
    shown_hit = np.zeros(len(b), dtype=bool)
    if len(a) == 0 or len(b) == 0:
        return truth_hit, shown_hit
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    ok = d <= max_distance_m
    if not ok.any():
        return truth_hit, shown_hit
    # A pair beyond the gate costs more than every feasible pair together: the assignment maximises matches first.
    r, c = linear_sum_assignment(np.where(ok, d, 1.0 + float(d[ok].sum())))
    kept = ok[r, c]
    truth_hit[r[kept]] = True
    shown_hit[c[kept]] = True
    return truth_hit, shown_hit


def match_shown(truth_xy: npt.ArrayLike, shown_xy: npt.ArrayLike, max_distance_m: float) -> npt.NDArray[np.bool_]:
    """Which shown centres ``(N, 2)`` match a truth centre ``(M, 2)`` one to one (see :func:`match_pairs`)."""
    return match_pairs(truth_xy, shown_xy, max_distance_m)[1]


def match_count(truth_xy: npt.ArrayLike, shown_xy: npt.ArrayLike, max_distance_m: float) -> int:
    """Number of one-to-one matches of :func:`match_shown`."""
    return int(np.count_nonzero(match_shown(truth_xy, shown_xy, max_distance_m)))


@dataclass(frozen=True)
class FrameCount:
    """One frame scored.

    Attributes:
        frame: frame number (KITTI) or index (scene).
        labelled: people labelled.
        shown: people shown that are scored (matches and false positives).
        matched: shown people matching a labelled one.
        ignored: people shown but not scored (in a DontCare region, or on a person nobody could see); the count an
            operator sees is ``shown + ignored``.
        labelled_by_kind: people labelled per kind (:data:`KINDS`), adding up to ``labelled``; empty when the labels
            have no kinds (a generated scene).
        matched_by_kind: matches per kind of the labelled person matched, adding up to ``matched``; empty with
            ``labelled_by_kind``.

    Raises:
        ValueError: counts that do not add up (a negative count, more matches than people labelled or shown, or
            per-kind counts that do not sum to the totals).
    """

    frame: int
    labelled: int
    shown: int
    matched: int
    ignored: int = 0
    labelled_by_kind: Mapping[str, int] = field(default_factory=dict)
    matched_by_kind: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if min(self.labelled, self.shown, self.matched, self.ignored) < 0:
            raise ValueError(f"frame {self.frame}: negative count")
        if self.matched > min(self.labelled, self.shown):
            raise ValueError(
                f"frame {self.frame}: {self.matched} matches of {self.labelled} labelled, {self.shown} shown"
            )
        if set(self.labelled_by_kind) != set(self.matched_by_kind):
            raise ValueError(f"frame {self.frame}: labelled_by_kind and matched_by_kind name different kinds")
        if self.labelled_by_kind and (
            sum(self.labelled_by_kind.values()) != self.labelled or sum(self.matched_by_kind.values()) != self.matched
        ):
            raise ValueError(f"frame {self.frame}: per-kind counts do not add up to the totals")
        if any(self.matched_by_kind[k] > n for k, n in self.labelled_by_kind.items()):
            raise ValueError(f"frame {self.frame}: more matches than people labelled of a kind")

    @property
    def in_view(self) -> int:
        """Every person shown (scored or ignored): the number on the operator's screen."""
        return self.shown + self.ignored

    @property
    def false_positives(self) -> int:
        """Shown people matching no labelled one."""
        return self.shown - self.matched

    @property
    def missed(self) -> int:
        """Labelled people no shown one matches."""
        return self.labelled - self.matched


@dataclass
class PeopleTally:
    """Frame counts of a run (the latest count of each frame wins) and their totals."""

    frames: dict[int, FrameCount] = field(default_factory=dict)

    def add(self, count: FrameCount) -> None:
        """Record one frame (replacing an earlier count of the same frame)."""
        self.frames[count.frame] = count

    @property
    def matched(self) -> int:
        """Matches over every frame."""
        return sum(c.matched for c in self.frames.values())

    @property
    def shown(self) -> int:
        """People shown over every frame."""
        return sum(c.shown for c in self.frames.values())

    @property
    def labelled(self) -> int:
        """People labelled over every frame."""
        return sum(c.labelled for c in self.frames.values())

    @property
    def kinds(self) -> tuple[str, ...]:
        """The kinds the frames are split by (those of :data:`KINDS` any frame counts, in that order)."""
        seen = {k for c in self.frames.values() for k in c.labelled_by_kind}
        return tuple(k for k in KINDS if k in seen) + tuple(sorted(seen - set(KINDS)))

    def labelled_of(self, kind: str) -> int:
        """People of ``kind`` labelled over every frame."""
        return sum(c.labelled_by_kind.get(kind, 0) for c in self.frames.values())

    def matched_of(self, kind: str) -> int:
        """Labelled people of ``kind`` matched over every frame."""
        return sum(c.matched_by_kind.get(kind, 0) for c in self.frames.values())

    def recall_of(self, kind: str) -> float | None:
        """Matches / people labelled, of one kind (None when nobody of that kind was labelled). There is no
        precision of a kind: a false positive matches no labelled person, so it has no kind."""
        n = self.labelled_of(kind)
        return self.matched_of(kind) / n if n else None

    @property
    def precision(self) -> float | None:
        """Matches / people shown (None when nothing was shown)."""
        return self.matched / self.shown if self.shown else None

    @property
    def recall(self) -> float | None:
        """Matches / people labelled (None when nobody was labelled)."""
        return self.matched / self.labelled if self.labelled else None

    def within_fraction(self, tolerance: int = COUNT_TOLERANCE) -> float | None:
        """Fraction of frames where the number shown (ignored ones included) is within ``tolerance`` of the number
        labelled."""
        if not self.frames:
            return None
        ok = sum(1 for c in self.frames.values() if abs(c.in_view - c.labelled) <= tolerance)
        return ok / len(self.frames)

    def mean_abs_count_error(self) -> float | None:
        """Mean over frames of ``|shown - labelled|`` (ignored ones included in the shown)."""
        if not self.frames:
            return None
        return float(np.mean([abs(c.in_view - c.labelled) for c in self.frames.values()]))

    def by_kind(self) -> dict[str, dict[str, float | int | None]]:
        """Per kind, the people labelled, matched and missed and the recall (empty when the labels have no kinds)."""
        out: dict[str, dict[str, float | int | None]] = {}
        for kind in self.kinds:
            labelled, matched = self.labelled_of(kind), self.matched_of(kind)
            out[kind] = {"labelled": labelled, "matched": matched, "missed": labelled - matched}
            out[kind]["recall"] = self.recall_of(kind)
        return out

    def as_dict(self) -> dict[str, Any]:
        """The totals and rates, for a JSON report; ``recall_by_kind`` (only recall splits by kind, see
        :meth:`recall_of`) when the labels have kinds."""
        doc: dict[str, Any] = {
            "frames": len(self.frames),
            "labelled": self.labelled,
            "shown": self.shown,
            "matched": self.matched,
            "ignored": sum(c.ignored for c in self.frames.values()),
            "precision": self.precision,
            "recall": self.recall,
            "within_2_fraction": self.within_fraction(COUNT_TOLERANCE),
            "mean_abs_count_error": self.mean_abs_count_error(),
        }
        if self.kinds:
            doc["recall_by_kind"] = self.by_kind()
        return doc


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def live_text(tally: PeopleTally, latest: FrameCount | None, what: str) -> str:
    """The live line's part: the latest frame's counts and the precision and recall so far."""
    now = "" if latest is None else f"{latest.in_view} shown / {latest.labelled} labelled, "
    return f"{what}: {now}precision {_fmt(tally.precision)} recall {_fmt(tally.recall)} so far"


def _kind_lines(tally: PeopleTally) -> list[str]:
    if not tally.kinds:
        return []
    parts = [
        f"{kind} {_fmt(tally.recall_of(kind))} ({tally.matched_of(kind)} of {tally.labelled_of(kind)})"
        for kind in tally.kinds
    ]
    return [
        "  recall by kind: " + ", ".join(parts),
        "  (precision is not split by kind: a false positive matches no labelled person, so it has no kind)",
    ]


def summary_text(tally: PeopleTally, what: str, min_score: float, match_distance_m: float) -> str:
    """The summary's lines on the people in view against the labels."""
    within = tally.within_fraction(COUNT_TOLERANCE)
    err = tally.mean_abs_count_error()
    return "\n".join(
        [
            f"people in view against the labels ({what}; confirmed tracks scoring >= {min_score:.2f}, "
            f"matched within {match_distance_m:.1f} m):",
            f"  precision {_fmt(tally.precision)}  recall {_fmt(tally.recall)}  "
            f"({tally.matched} matched, {tally.shown - tally.matched} false, {tally.labelled - tally.matched} missed "
            f"over {len(tally.frames)} frames)",
            *_kind_lines(tally),
            f"  people shown within {COUNT_TOLERANCE} of the labelled count on "
            f"{'-' if within is None else f'{100 * within:.1f} %'} of frames (mean |shown - labelled| "
            f"{_fmt(err)})",
        ]
    )


# ---------------------------------------------------------------------------------------------------- KITTI


@dataclass(frozen=True)
class KittiLabels:
    """The label and calibration files of one KITTI sequence."""

    labels: Path
    calib: Path


def find_kitti_labels(folder: Path) -> KittiLabels | None:
    """The label and calibration files beside a folder of KITTI frames, or None when there are none.

    Two layouts: the kit's (``SEQ/velodyne/*.bin``, ``SEQ/label_NNNN.txt``, ``SEQ/calib_NNNN.txt``; ``folder`` is
    ``SEQ`` or its ``velodyne``) and KITTI tracking's (``training/velodyne/NNNN/*.bin``,
    ``training/label_02/NNNN.txt``, ``training/calib/NNNN.txt``; ``folder`` is ``training/velodyne/NNNN``).
    """
    folder = Path(folder)
    for root in (folder, folder.parent) if folder.name == "velodyne" else (folder,):
        labels = sorted(root.glob("label_*.txt"))
        calibs = sorted(root.glob("calib_*.txt"))
        if labels and calibs:
            return KittiLabels(labels[0], calibs[0])
    if folder.parent.name == "velodyne":
        training = folder.parent.parent
        labels_path = training / "label_02" / f"{folder.name}.txt"
        calib_path = training / "calib" / f"{folder.name}.txt"
        if labels_path.is_file() and calib_path.is_file():
            return KittiLabels(labels_path, calib_path)
    return None


def _parse_labels(path: Path, calib: Calibration) -> tuple[dict[int, F64], dict[int, tuple[str, ...]], dict[int, F64]]:
    """Per frame, the people's LiDAR boxes (M, 7), their kinds (M,) and the DontCare image regions (K, 4) of a label
    file."""
    people: dict[int, list[list[float]]] = {}
    kinds: dict[int, list[str]] = {}
    dontcare: dict[int, list[list[float]]] = {}
    try:
        text = path.read_text()
    except OSError as exc:
        raise LabelError(f"label file {path} cannot be read: {exc}") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        cols = line.split()
        if not cols:
            continue
        if len(cols) < 17:
            raise LabelError(f"label file {path}:{lineno}: expected 17 columns, got {len(cols)}")
        try:
            frame = int(cols[0])
            values = [float(v) for v in cols[6:17]]
        except ValueError:
            raise LabelError(f"label file {path}:{lineno}: not a KITTI tracking label row") from None
        if cols[2] == "DontCare":
            dontcare.setdefault(frame, []).append(values[0:4])
        elif cols[2] in PERSON_KINDS:
            people.setdefault(frame, []).append(values[4:11])
            kinds.setdefault(frame, []).append(KIND_OF[cols[2]])
    boxes = {k: camera_box_to_lidar(v, calib) for k, v in people.items()}
    regions = {k: np.asarray(v, dtype=np.float64).reshape(-1, 4) for k, v in dontcare.items()}
    return boxes, {k: tuple(v) for k, v in kinds.items()}, regions


@dataclass(frozen=True)
class KittiTruth:
    """The labelled people of a KITTI sequence, scored inside camera 2's field of view.

    Attributes:
        people: per frame number, the labelled people's LiDAR-frame boxes ``(M, 7)``.
        kinds: per frame number, the kind (:data:`KINDS`) of each labelled person, in the order of ``people``.
        dontcare: per frame number, DontCare image regions ``(K, 4)`` x1, y1, x2, y2 pixels.
        calib: the sequence calibration.
        frame_numbers: the frame number of each replayed ``.bin`` in replay order (from the file names).
        image_wh: image size of camera 2, pixels.
        match_distance_m: BEV centre distance up to which a shown track can match a labelled person.
    """

    people: dict[int, F64]
    kinds: dict[int, tuple[str, ...]]
    dontcare: dict[int, F64]
    calib: Calibration
    frame_numbers: tuple[int, ...]
    image_wh: tuple[int, int] = KITTI_IMAGE_WH
    match_distance_m: float = KITTI_MATCH_DISTANCE_M

    @staticmethod
    def load(files: KittiLabels, frames_dir: Path) -> KittiTruth:
        """Read the labels and calibration; ``frames_dir`` holds the ``.bin`` frames being replayed.

        Raises:
            LabelError: a file is missing, unreadable or malformed.
        """
        try:
            calib = read_calibration(files.calib)
        except (OSError, ValueError) as exc:
            raise LabelError(f"calibration {files.calib}: {exc}") from None
        people, kinds, dontcare = _parse_labels(files.labels, calib)
        numbers = []
        for p in sorted(Path(frames_dir).glob("*.bin")):
            try:
                numbers.append(int(p.stem))
            except ValueError:
                raise LabelError(f"KITTI frame {p} is not named by its frame number") from None
        return KittiTruth(people=people, kinds=kinds, dontcare=dontcare, calib=calib, frame_numbers=tuple(numbers))

    def frame_of_seq(self, seq: int) -> int | None:
        """The frame number of the ``seq``-th replayed frame (a looped replay starts again), None if unknown."""
        if not self.frame_numbers or seq < 0:
            return None
        return self.frame_numbers[seq % len(self.frame_numbers)]

    def in_view(self, boxes: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Which LiDAR-frame boxes ``(N, 7)`` overlap camera 2's image."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        return in_camera_fov(b, self.calib.lidar_to_rect, self.calib.project_rect, self.image_wh)

    def _in_dontcare(self, frame: int, boxes: F64) -> npt.NDArray[np.bool_]:
        regions = self.dontcare.get(frame)
        if regions is None or len(boxes) == 0:
            return np.zeros(len(boxes), dtype=bool)
        uv = self.calib.project_rect(self.calib.lidar_to_rect(boxes[:, :3]))
        u, v = uv[:, 0:1], uv[:, 1:2]
        inside = (u >= regions[:, 0]) & (u <= regions[:, 2]) & (v >= regions[:, 1]) & (v <= regions[:, 3])
        return np.asarray(inside.any(axis=1))

    def score(self, frame: int, boxes: npt.ArrayLike) -> FrameCount:
        """Score the shown people's LiDAR-frame boxes ``(N, 7)`` of one frame number."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        b = b[self.in_view(b)]
        truth = self.people.get(frame, np.zeros((0, 7)))
        kinds = self.kinds.get(frame, ())
        found, hit = match_pairs(truth[:, :2], b[:, :2], self.match_distance_m)
        found_kinds = [kind for kind, f in zip(kinds, found, strict=True) if f]
        ignored = ~hit & self._in_dontcare(frame, b)
        n_ignored = int(ignored.sum())
        return FrameCount(
            frame,
            len(truth),
            len(b) - n_ignored,
            int(hit.sum()),
            n_ignored,
            labelled_by_kind={k: kinds.count(k) for k in KINDS},
            matched_by_kind={k: found_kinds.count(k) for k in KINDS},
        )


# ---------------------------------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class SceneTruth:
    """The people of a generated scene (its ground truth), scored over the whole site.

    Attributes:
        gt: the scene's ground truth.
        min_points: people with fewer returns than this in a frame are ignored there.
        match_distance_m: BEV centre distance up to which a shown track can match a person.
    """

    gt: GroundTruth
    min_points: int = 10
    match_distance_m: float = SCENE_MATCH_DISTANCE_M

    def frame_at(self, stamp_ns: int) -> int | None:
        """The ground-truth frame index at scan time ``stamp_ns`` (None outside the scene)."""
        fr = self.gt.frame_at(stamp_ns)
        return None if fr is None else fr.frame

    def score(self, frame: int, boxes: npt.ArrayLike) -> FrameCount:
        """Score the shown people's site-frame boxes ``(N, 7)`` of frame index ``frame``."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        fr = self.gt.frames[frame]
        visible = fr.visible(self.min_points)
        truth = fr.boxes[visible]
        hit = match_shown(truth[:, :2], b[:, :2], self.match_distance_m)
        # Tracks on people nobody could see are neither matches nor false positives.
        rest = ~hit
        on_hidden = match_shown(fr.boxes[~visible][:, :2], b[rest][:, :2], self.match_distance_m)
        n_ignored = int(on_hidden.sum())
        return FrameCount(frame, len(truth), len(b) - n_ignored, int(hit.sum()), n_ignored)


def boxes_of(tracks: Sequence[Track]) -> F64:
    """``(N, 7)`` boxes of tracks."""
    return np.asarray([t.box for t in tracks], dtype=np.float64).reshape(-1, 7)


class LiveScore:
    """Scores a run's TrackFrames as they arrive (each frame once), for the live line.

    ``frame_of`` maps a TrackFrame to the labelled frame it shows (None: not known, left out).
    """

    def __init__(
        self,
        truth: KittiTruth | SceneTruth,
        min_score: float,
        frame_of: Callable[[TrackFrame], int | None],
    ):
        self.truth = truth
        self.min_score = min_score
        self.frame_of = frame_of
        self.tally = PeopleTally()
        self.latest: FrameCount | None = None
        self._done = 0

    def update(self, track_frames: Sequence[TrackFrame]) -> None:
        """Score the frames of ``track_frames`` (the whole list so far) not yet scored."""
        for tf in track_frames[self._done :]:
            frame = self.frame_of(tf)
            if frame is None:
                continue
            self.latest = self.truth.score(frame, boxes_of(shown_people(tf.tracks, self.min_score)))
            self.tally.add(self.latest)
        self._done = len(track_frames)


def score_frames(
    truth: KittiTruth | SceneTruth,
    track_frames: Iterable[TrackFrame],
    min_score: float,
    frame_of: Callable[[TrackFrame], int | None],
) -> PeopleTally:
    """Score every TrackFrame of a run (see :class:`LiveScore`)."""
    live = LiveScore(truth, min_score, frame_of)
    live.update(list(track_frames))
    return live.tally
