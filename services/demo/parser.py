"""The parsers of ``spbtrack demo`` and ``spbtrack eval scene``, and the demo's settings.

This module imports nothing beyond the standard library, so ``spbtrack demo --help`` costs no numpy, Zenoh or
pipeline import; the handlers (:mod:`services.demo.cli`, with the offline run it starts) are imported when the
command runs.
"""

from __future__ import annotations

import argparse

DEMO_DESCRIPTION = """\
``spbtrack demo`` with no arguments generates (or reuses from the user's cache) a 60 s office scene, runs router,
ingestor, detector, tracker, counting and dashboard as separate processes over Zenoh replaying at real time,
prints live counts, and ends with the accuracy against the scene's ground truth. ``--pcap``, ``--kitti-dir`` and
``--config`` run it on a real recording or a user's site config instead. With labels (a KITTI folder's label file, a
scene's ground truth) the live line and the summary also give the precision and recall of the people in view
(services/demo/truth.py); KITTI input uses the tracker preset tuned on KITTI.
"""

DEFAULT_SCENE = "office"
DEFAULT_PEOPLE = 12
DEFAULT_DURATION_S = 60.0
DEFAULT_SEED = 1

# The live demo shares its machine with whatever else runs there. The tracker waits longer for a lagging sensor's
# frame (a slot is released at once when every sensor is in, so an idle machine sees no extra latency) and steps
# empty slots only after a longer silence, so a stalled stage's frames are still tracked when they arrive. The
# detector keeps latest-frame-wins: measured with one core busy, a queue of 4 frames per sensor skipped as many
# frames and tracked staler ones (548-557 of 600 frames with tracks, against 580-594 with 1).
DEMO_DETECTOR_QUEUE = 1
DEMO_DETECTOR_WORKERS = 1
DEMO_REORDER_WINDOW_MS = 300.0
DEMO_IDLE_STEP_S = 1.5
#: KITTI input: the tracker preset tuned on KITTI, and the output threshold of "people in view" (confirmed tracks
#: scoring at or above it). 0.8 is the lowest at which the count stays within 2 of the labelled count on at least
#: 90 % of the frames of KITTI sequence 0000 (the only labelled real points at hand, so it is tuned on them); lower
#: thresholds show more of the cyclist and far more clutter (docs/detector.md).
KITTI_TRACKER_PRESET = "core"
KITTI_MIN_SCORE = 0.8


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``demo``."""
    p = subparsers.add_parser(
        "demo",
        help="run the whole pipeline (router, ingestor, detector, tracker, counting, dashboard) on a scene",
        description=DEMO_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--pcap", help="replay this Hesai pcap (one sensor at the site origin) instead of a scene")
    src.add_argument("--kitti-dir", help="replay this folder of KITTI .bin frames (10 Hz) instead of a scene")
    src.add_argument("--config", help="run a site config of your own (its sensors' sources)")
    p.add_argument("--model", choices=("qt128", "xt32", "qt64"), default="qt128", help="sensor model of --pcap")
    p.add_argument("--scene", default=DEFAULT_SCENE, help="generated scene: office, lobby or corridor")
    p.add_argument("--people", type=int, default=DEFAULT_PEOPLE, help="people in the generated scene")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="length of the scene, seconds")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the generated scene")
    p.add_argument("--speed", type=float, default=None, help="replay speed factor (default 1 = real time)")
    p.add_argument("--backend", default="geometric", help="detector backend (geometric, geometric+pointnet or pillars)")
    p.add_argument(
        "--min-score",
        type=float,
        default=None,
        help="output threshold: confirmed tracks scoring at or above it are the people in view "
        f"(default {KITTI_MIN_SCORE:g} with --kitti-dir, else 0: every confirmed track)",
    )
    p.add_argument("--no-dashboard", action="store_true", help="do not start the web dashboard")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="flow control: each frame is sent once the previous one's detections are out, never faster than "
        "--speed (no frame skipped or lost, whatever the machine's load)",
    )
    p.add_argument("--dashboard-port", type=int, default=8090, help="dashboard HTTP port (0 = any free port)")
    p.add_argument("--run-dir", help="folder for configs, logs and state (default: a new temporary folder)")
    p.add_argument("--json", help="write the accuracy figures to this JSON file")
    p.add_argument(
        "--detector-workers", type=int, default=DEMO_DETECTOR_WORKERS, help="detector worker processes (default 1)"
    )
    p.add_argument(
        "--detector-queue",
        type=int,
        default=DEMO_DETECTOR_QUEUE,
        help=f"frames queued per sensor in each detector worker (default {DEMO_DETECTOR_QUEUE}; 1 = latest wins)",
    )
    p.add_argument(
        "--reorder-window-ms",
        type=float,
        default=DEMO_REORDER_WINDOW_MS,
        help=f"tracker's wait for a lagging sensor, ms (default {DEMO_REORDER_WINDOW_MS:g})",
    )
    p.add_argument(
        "--idle-step-s",
        type=float,
        default=DEMO_IDLE_STEP_S,
        help=f"tracker's silence before empty steps, s (default {DEMO_IDLE_STEP_S:g})",
    )
    p.set_defaults(func=_run_demo)


def register_eval(eval_subparsers: argparse._SubParsersAction) -> None:
    """Add ``eval scene``."""
    p = eval_subparsers.add_parser(
        "scene",
        help="run the whole pipeline over Zenoh on a generated scene and score it against its ground truth",
    )
    p.add_argument("scene_dir", help="a folder written by 'spbtrack simulate'")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="replay at real time, as live (default: as fast as the detector keeps up, never skipping a frame)",
    )
    p.add_argument("--speed", type=float, default=0.0, help="replay speed cap without --realtime (default 0 = no cap)")
    p.add_argument("--backend", default="geometric", help="detector backend")
    p.add_argument("--run-dir", help="folder for configs, logs and state (default: a new temporary folder)")
    p.add_argument("--json", help="write the figures to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no live status lines")
    p.add_argument(
        "--offline",
        action="store_true",
        help="run the same cores in this one process, deterministically (no Zenoh, recorded sensor stamps)",
    )
    p.add_argument(
        "--cache-dir", help="with --offline: folder of cached detections (.npz per sensor, backend and options)"
    )
    p.add_argument("--detect-config", help="with --offline: a 'spbtrack detect' config (backend, detector options)")
    p.add_argument("--track-config", help="with --offline: a 'spbtrack track' config (tracker, rate, fusion)")
    p.add_argument("--count-config", help="with --offline: a 'spbtrack count' config (counting rules)")
    p.set_defaults(func=_run_eval_scene)


def _run_demo(args: argparse.Namespace) -> int:
    from services.demo.cli import run_demo

    return run_demo(args)


def _run_eval_scene(args: argparse.Namespace) -> int:
    from services.demo.cli import run_eval_scene  # --offline too: it hands over to services.demo.offline

    return run_eval_scene(args)
