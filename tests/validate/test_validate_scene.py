"""``spbtrack validate`` on generated scenes on disk: agreement with ``spbtrack eval scene --offline`` on an office
scene, and the real ``spbtrack validate`` process against a CSV of manual counts (written from the ground truth
with jitter, one row left out and one made up), its exit codes, its JSON and its HTML in a real headless browser."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from services.cli import main as spbtrack
from services.simulator.generate import SimulationOptions, generate
from services.simulator.groundtruth import load_ground_truth
from shared.sim.people import WalkerOptions

REPO_ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
#: Walkers who stop only briefly and come back soon: several door crossings in a 10 s scene.
BUSY = WalkerOptions(stand_range_s=(0.5, 2.0), respawn_range_s=(0.2, 1.0))


@pytest.fixture(scope="module")
def office(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 s of the office with 5 door crossings (the pipeline counts all of them with the default rules)."""
    out = tmp_path_factory.mktemp("validate-office")
    generate(SimulationOptions(scene="office", people=8, duration_s=10.0, seed=19, walkers=BUSY), out, None, 1)
    return out


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 s of the corridor with 6 crossings on three lines (the pipeline counts each of them)."""
    out = tmp_path_factory.mktemp("validate-corridor")
    generate(SimulationOptions(scene="corridor", people=8, duration_s=10.0, seed=5, walkers=BUSY), out, None, 1)
    return out


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Detections cached across the runs of one scene (the tracker and counting rerun each time)."""
    return tmp_path_factory.mktemp("validate-cache")


def _eval_offline(scene: Path, cache: Path, out: Path, *extra: str) -> dict[str, Any]:
    code = spbtrack(["eval", "scene", str(scene), "--offline", "--cache-dir", str(cache), "--json", str(out), *extra])
    assert code == 0
    fig: dict[str, Any] = json.loads(out.read_text())
    return fig


def test_validate_agrees_with_eval_scene_on_an_office_scene(office: Path, cache: Path, tmp_path: Path) -> None:
    # Two line bands wider than the default, which lose some crossings: two different non-zero errors (the default
    # rules count all five crossings of this scene).
    variants = []
    for name, band_m in (("wider", 0.8), ("wide", 1.5)):
        path = tmp_path / f"{name}-band.yaml"
        path.write_text(f"counting:\n  line_band_m: {band_m}\n", encoding="utf-8")
        variants.append((name, ["--count-config", str(path)]))
    errors = []
    for name, extra in variants:
        fig = _eval_offline(office, cache, tmp_path / f"eval-{name}.json", *extra)
        code = spbtrack(
            ["validate", str(office), "--cache-dir", str(cache), "--json", str(tmp_path / f"{name}.json"), *extra]
        )
        rep = json.loads((tmp_path / f"{name}.json").read_text())
        assert rep["reference"]["kind"] == "ground_truth"
        assert rep["counts"]["count_error_pct"] == fig["count_error_pct"]
        assert code == (0 if fig["count_error_pct"] <= 5.0 and rep["occupancy"]["pass"] else 1)
        assert rep["counts"]["totals"]["reference"] == fig["true_crossings"]
        assert rep["counts"]["totals"]["counted"] == fig["counted_crossings"]
        for line, row in fig["lines"].items():
            for d in ("in", "out"):
                assert rep["counts"]["lines"][line][d]["reference"] == row[f"true_{d}"]
                assert rep["counts"]["lines"][line][d]["counted"] == row[f"counted_{d}"]
        assert rep["occupancy"]["checked"]
        assert {z: v["mae"] for z, v in rep["occupancy"]["zones"].items()} == pytest.approx(fig["zone_occupancy_mae"])
        errors.append(fig["count_error_pct"])
    # Measured: 20.0 % (1 of 5 missed) and 60.0 % (3 of 5 missed); the equality above is on non-zero figures.
    assert errors[0] > 0.0 and errors[1] > errors[0]


def _process(*argv: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    return subprocess.run(
        [sys.executable, "-m", "services", *argv],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )


def _manual_counts(scene: Path, path: Path, drop_line: str, made_up: tuple[float, str, str]) -> float:
    """A CSV of 'manual' counts from the ground truth: jittered by up to 0.5 s, alternately as seconds from the
    start and as ISO-8601 times at UTC+1, the crossing of ``drop_line`` left out and ``made_up`` added.

    Returns the time of the crossing left out, seconds from the start."""
    gt = load_ground_truth(scene)
    start_ns = int(gt.meta["first_stamp_ns"])
    rng = np.random.default_rng(7)
    rows = ["time,line,direction,note"]
    dropped = [c for c in gt.crossings if c.line == drop_line]
    assert len(dropped) == 1, "the scene should have exactly one crossing of the line left out"
    for k, c in enumerate(gt.crossings):
        if c.line == drop_line:
            continue
        t_s = max(0.0, (c.stamp_ns - start_ns) / 1e9 + float(rng.uniform(-0.5, 0.5)))
        if k % 2:
            when = datetime.fromtimestamp(start_ns / 1e9, tz=UTC) + timedelta(seconds=t_s)
            cell = when.astimezone(timezone(timedelta(hours=1))).isoformat(timespec="milliseconds")
        else:
            cell = f"{t_s:.2f}"
        rows.append(f"{cell},{c.line},{c.direction},")
    rows.append(f"{made_up[0]:.2f},{made_up[1]},{made_up[2]},nobody crossed here")
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return (dropped[0].stamp_ns - start_ns) / 1e9


def test_validate_process_against_manual_counts(corridor: Path, cache: Path, tmp_path: Path) -> None:
    counts = tmp_path / "manual.csv"
    dropped_s = _manual_counts(corridor, counts, "end_west", (3.0, "end_east", "in"))
    gt = load_ground_truth(corridor)
    occupancy = tmp_path / "occupancy.csv"
    occupancy.write_text(
        "time,zone,count\n"
        + "".join(
            f"{t:g},{z},{gt.frames[round(t * 10)].occupancy[z]}\n"
            for t in (3.0, 6.0, 9.0)
            for z in ("corridor", "middle")
        ),
        encoding="utf-8",
    )
    report, page = tmp_path / "report.json", tmp_path / "report.html"
    args = [
        "validate",
        str(corridor),
        "--counts",
        str(counts),
        "--occupancy",
        str(occupancy),
        "--cache-dir",
        str(cache),
    ]
    proc = _process(*args, "--json", str(report), "--html", str(page))
    assert proc.returncode == 1, proc.stderr  # 2 of 6 off: 33 % against the default 5 %
    assert "result: FAIL" in proc.stdout and "missed at 3.0 s" in proc.stdout

    # The premise, from the evaluation against the ground truth: the pipeline counts this scene exactly.
    fig = _eval_offline(corridor, cache, tmp_path / "eval.json")
    assert fig["count_error_pct"] == 0.0 and fig["true_crossings"] == 6

    rep = json.loads(report.read_text())
    lines = rep["counts"]["lines"]
    # The crossing left out of the CSV is an extra count; the made-up row a missed one.
    assert (lines["end_west"]["out"]["reference"], lines["end_west"]["out"]["counted"]) == (0, 1)
    assert lines["end_west"]["out"]["extra"] == 1 and lines["end_west"]["out"]["matched"] == 0
    assert abs(lines["end_west"]["out"]["extra_s"][0] - dropped_s) <= 2.0
    assert (lines["end_east"]["in"]["reference"], lines["end_east"]["in"]["counted"]) == (1, 0)
    assert lines["end_east"]["in"]["missed"] == 1 and lines["end_east"]["in"]["missed_s"] == [3.0]
    assert lines["office_a"]["out"]["matched"] == 3 and lines["office_a"]["out"]["missed"] == 0
    assert lines["office_b"]["in"]["matched"] == 1 and lines["office_b"]["out"]["matched"] == 1
    assert rep["counts"]["totals"] == {"reference": 6, "counted": 6, "matched": 5, "missed": 1, "extra": 1}
    assert rep["counts"]["count_error_pct"] == pytest.approx(100 * 2 / 6)
    assert not lines["end_west"]["pass"] and not lines["end_east"]["pass"] and lines["office_a"]["pass"]
    assert rep["pass"] is False and rep["reference"]["kind"] == "csv"
    occ = rep["occupancy"]
    assert occ["checked"] and {z: v["samples"] for z, v in occ["zones"].items()} == {"corridor": 3, "middle": 3}

    # A looser overall target, and the two one-crossing lines allowed their 100 %: a pass.
    loose = _process(
        *args, "--target-count-error-pct", "40", "--line-target", "end_west=100", "--line-target", "end_east=100"
    )
    assert loose.returncode == 0, loose.stderr
    assert "result: PASS" in loose.stdout

    _check_html_renders(page, tmp_path)


def _check_html_renders(page: Path, tmp_path: Path) -> None:
    text = page.read_text(encoding="utf-8")
    assert "data:image/png;base64," in text and "http://" not in text and "https://" not in text
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"the HTML report was written but not rendered: no headless browser at {CHROMIUM}")
    shot = tmp_path / "report.png"
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'chromium-profile'}",
            f"--screenshot={shot}",
            "--window-size=1100,1300",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    image = pytest.importorskip("matplotlib.image")
    rgb = (image.imread(shot)[:, :, :3] * 255).astype(np.int16)

    def pixels(colour: tuple[int, int, int]) -> int:
        return int((np.abs(rgb - np.array(colour)).max(axis=2) <= 12).sum())

    # The red FAIL badge (page styles) and the plot's blue "in" and red "out" lines (the embedded image) show.
    assert pixels((0xC6, 0x28, 0x28)) > 500
    assert pixels((0x1F, 0x77, 0xB4)) > 200
    assert pixels((0xD6, 0x27, 0x28)) > 200


def test_bad_input_exits_2_naming_the_file(corridor: Path, tmp_path: Path) -> None:
    missing = tmp_path / "no-such.csv"
    proc = _process("validate", str(corridor), "--counts", str(missing))
    assert proc.returncode == 2 and f"{missing}: no such file" in proc.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("time,line,direction\n1.5,office_a,in\n2.0,office_a,sideways\n", encoding="utf-8")
    proc = _process("validate", str(corridor), "--counts", str(bad))
    assert proc.returncode == 2 and f"{bad}:3: direction 'sideways'" in proc.stderr
    assert proc.stdout == ""
    # No reference at all: a site config alone has no ground truth.
    assert spbtrack(["validate", str(corridor / "site.yaml")]) == 2
    assert spbtrack(["validate", str(tmp_path / "nowhere")]) == 2
    assert spbtrack(["validate", str(corridor), "--counts", str(bad), "--line-target", "lobby=3"]) == 2


def test_a_site_config_with_its_recordings_gives_the_same_report(corridor: Path, cache: Path, tmp_path: Path) -> None:
    counts = tmp_path / "manual.csv"
    _manual_counts(corridor, counts, "end_west", (3.0, "end_east", "in"))
    reports: list[dict[str, Any]] = []
    for recording in (corridor, corridor / "site.yaml"):
        out = tmp_path / f"{len(reports)}.json"
        argv = ["validate", str(recording), "--counts", str(counts), "--cache-dir", str(cache), "--json", str(out)]
        assert spbtrack(argv) == 1
        reports.append(json.loads(out.read_text()))
    assert reports[0]["counts"] == reports[1]["counts"]
    assert reports[1]["occupancy"] == {
        "checked": False,
        "reason": "no --occupancy file was given",
        "zones": {},
        "pass": True,
    }


def test_a_site_without_recordings_exits_2_naming_it(corridor: Path, tmp_path: Path) -> None:
    text = (corridor / "site.yaml").read_text(encoding="utf-8")
    counts = tmp_path / "manual.csv"
    counts.write_text("time,line,direction\n1,office_a,in\n", encoding="utf-8")
    moved = tmp_path / "moved.yaml"
    moved.write_text(text, encoding="utf-8")  # relative pcap paths now point into tmp_path
    proc = _process("validate", str(moved), "--counts", str(counts))
    assert proc.returncode == 2 and "qt_a.pcap: no such file (the recording of sensor" in proc.stderr
    site = yaml.safe_load(text)
    site["sensors"][0]["source"] = {"kind": "udp", "port": 2368}
    live = tmp_path / "live.yaml"
    live.write_text(yaml.safe_dump(site), encoding="utf-8")
    proc = _process("validate", str(live), "--counts", str(counts))
    assert proc.returncode == 2 and "has a udp source; validate runs on recordings" in proc.stderr
