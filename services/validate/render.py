"""The acceptance report as console text and as a one-page self-contained HTML file.

The HTML page carries everything inline (styles and the plot as an embedded PNG): it opens from a mail attachment
or a USB stick with no network. The plot draws, per line, the cumulative counts over time of each direction,
counted (solid) against the reference (dashed), with the missed and extra crossings marked.
"""

from __future__ import annotations

import base64
import html
import io
from typing import Any

from services.validate.core import DIRECTIONS

#: Most missed or extra crossings listed one by one per line and direction in the console text.
MAX_LISTED = 8


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _times(values: list[float]) -> str:
    shown = ", ".join(f"{t:.1f}" for t in values[:MAX_LISTED])
    more = f" (+{len(values) - MAX_LISTED} more)" if len(values) > MAX_LISTED else ""
    return f"{shown}{more} s"


def format_text(report: dict[str, Any]) -> str:
    """The report as console text."""
    c = report["counts"]
    ref = report["reference"]
    out = [
        f"validation of {report['recording']} against {ref['description']}",
        f"  recording: {report['duration_s']:.1f} s from {report['recording_start_iso']}; "
        f"matching tolerance {c['tolerance_s']:g} s",
        "  line crossings (reference / counted: matched, missed, extra; error = |counted - reference| / reference):",
    ]
    for line, row in c["lines"].items():
        out.append(
            f"    {line}: error {row['count_error_pct']:.1f} % (target {row['target_pct']:g} %) {_verdict(row['pass'])}"
        )
        for d in DIRECTIONS:
            r = row[d]
            out.append(
                f"      {d:<3} reference {r['reference']:>4}  counted {r['counted']:>4}:  matched {r['matched']:>4}  "
                f"missed {r['missed']:>3}  extra {r['extra']:>3}  error {r['error_pct']:.1f} %"
            )
            if r["missed_s"]:
                out.append(f"          missed at {_times(r['missed_s'])}")
            if r["extra_s"]:
                out.append(f"          extra at {_times(r['extra_s'])}")
    t = c["totals"]
    out.append(
        f"  all lines: reference {t['reference']}, counted {t['counted']}: matched {t['matched']}, "
        f"missed {t['missed']}, extra {t['extra']}"
    )
    out.append(
        f"  count error {c['count_error_pct']:.1f} % (target {c['target_count_error_pct']:g} %); "
        f"missed + extra {c['match_error_pct']:.1f} % of the reference"
    )
    occ = report["occupancy"]
    if not occ["checked"]:
        out.append(f"  zone occupancy: not checked ({occ['reason']})")
    else:
        target = "" if occ["target_mae"] is None else f" (target mean error {occ['target_mae']:g})"
        out.append(f"  zone occupancy against the reference, persons{target}:")
        for zone, z in occ["zones"].items():
            if not z["samples"]:
                out.append(f"    {zone}: no reference sample")
                continue
            mark = "" if occ["target_mae"] is None else f" {_verdict(z['pass'])}"
            out.append(
                f"    {zone}: mean absolute error {z['mae']:.2f}, largest {z['max_abs_error']} "
                f"over {z['samples']} samples{mark}"
            )
    out.append(f"result: {_verdict(report['pass'])}")
    return "\n".join(out)


def _cumulative(times_s: list[float], end_s: float) -> tuple[list[float], list[int]]:
    xs = [0.0, *times_s, max(end_s, times_s[-1] if times_s else 0.0)]
    ys = [0, *range(1, len(times_s) + 1), len(times_s)]
    return xs, ys


def plot_png(report: dict[str, Any]) -> bytes:
    """The cumulative counts plot as PNG bytes (matplotlib, off-screen)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.ticker import MaxNLocator

    lines = report["counts"]["lines"]
    end_s = float(report["duration_s"])
    n = max(1, len(lines))
    cols = 1 if n <= 2 else 2
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(10.0, 2.3 * rows + 0.5), squeeze=False, sharex=True)
    colours = {"in": "#1f77b4", "out": "#d62728"}
    try:
        flat = list(axes.flat)
        for ax in flat[n:]:
            ax.set_visible(False)
        for ax, (line, row) in zip(flat, lines.items(), strict=False):
            top = 1
            for d in DIRECTIONS:
                r = row[d]
                top = max(top, len(r["counted_s"]), len(r["reference_s"]))
                xs, ys = _cumulative(r["counted_s"], end_s)
                ax.step(xs, ys, where="post", color=colours[d], lw=1.8, label=f"{d} counted")
                xs, ys = _cumulative(r["reference_s"], end_s)
                ax.step(xs, ys, where="post", color=colours[d], lw=1.2, ls="--", label=f"{d} reference")
                if r["missed_s"]:
                    ax.plot(r["missed_s"], [0] * len(r["missed_s"]), "v", color=colours[d], ms=8, mfc="none")
                if r["extra_s"]:
                    ax.plot(r["extra_s"], [0] * len(r["extra_s"]), "^", color=colours[d], ms=8)
            ax.set_ylim(-0.3, top + 0.6)
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_title(f"line {line}: error {row['count_error_pct']:.1f} %", fontsize=10, loc="left")
            ax.set_ylabel("crossings")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left", ncol=2)
        for ax in axes[-1, :]:
            ax.set_xlabel("s from the recording start")
        fig.suptitle(
            "cumulative crossings: counted (solid) and reference (dashed); markers: v missed, ^ extra", fontsize=10
        )
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
    finally:
        plt.close(fig)
    return buf.getvalue()


_STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 60em; color: #222; }
h1 { font-size: 1.4em; margin-bottom: 0.2em; }
.verdict { font-size: 1.1em; font-weight: bold; padding: 0.2em 0.6em; border-radius: 0.3em; color: #fff; }
.pass { background: #2e7d32; } .fail { background: #c62828; }
table { border-collapse: collapse; margin: 0.6em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td.l { text-align: left; }
.meta { color: #555; font-size: 0.9em; }
img { max-width: 100%; }
td .verdict { font-size: 0.85em; padding: 0.1em 0.4em; }
"""


def format_html(report: dict[str, Any]) -> str:
    """The report as a one-page self-contained HTML document."""
    e = html.escape
    c = report["counts"]
    ok = bool(report["pass"])
    rows = []
    for line, row in c["lines"].items():
        for i, d in enumerate(DIRECTIONS):
            r = row[d]
            head = ""
            if i == 0:
                cls = "pass" if row["pass"] else "fail"
                head = (
                    f'<td class="l" rowspan="2">{e(line)}</td>'
                    f'<td rowspan="2">{row["count_error_pct"]:.1f} % / {row["target_pct"]:g} % '
                    f'<span class="verdict {cls}">{_verdict(row["pass"])}</span></td>'
                )
            rows.append(
                f"<tr>{head}<td class='l'>{d}</td><td>{r['reference']}</td><td>{r['counted']}</td>"
                f"<td>{r['matched']}</td><td>{r['missed']}</td><td>{r['extra']}</td>"
                f"<td>{r['error_pct']:.1f} %</td></tr>"
            )
    t = c["totals"]
    occ = report["occupancy"]
    if not occ["checked"]:
        occ_html = f"<p>Not checked: {e(occ['reason'])}.</p>"
    else:
        judged = occ["target_mae"] is not None

        def _zone_row(zone: str, v: dict[str, Any]) -> str:
            mae = "-" if v["mae"] is None else format(v["mae"], ".2f")
            worst = "-" if v["max_abs_error"] is None else v["max_abs_error"]
            verdict = ""
            if judged and not v["samples"]:
                verdict = "<td>not checked</td>"
            elif judged:
                cls = "pass" if v["pass"] else "fail"
                verdict = f'<td><span class="verdict {cls}">{_verdict(v["pass"])}</span></td>'
            return (
                f"<tr><td class='l'>{e(zone)}</td><td>{v['samples']}</td><td>{mae}</td><td>{worst}</td>{verdict}</tr>"
            )

        zrows = "".join(_zone_row(z, v) for z, v in occ["zones"].items())
        target = f" / target {occ['target_mae']:g}" if judged else ""
        occ_html = (
            "<p>Persons in each zone, the pipeline against the reference samples at the nearest moment.</p>"
            "<table><tr><th>zone</th><th>samples</th><th>mean abs. error</th><th>largest error</th>"
            f"{'<th>' + target.lstrip(' /') + '</th>' if judged else ''}</tr>{zrows}</table>"
        )
    png = base64.b64encode(plot_png(report)).decode("ascii")
    ref = report["reference"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>SpbTrack acceptance check: {e(report["site"])}</title>
<style>{_STYLE}</style></head><body>
<h1>Acceptance check of site {e(report["site"])}
<span class="verdict {"pass" if ok else "fail"}">{_verdict(ok)}</span></h1>
<p class="meta">Recording {e(str(report["recording"]))}: {report["duration_s"]:.1f} s from
{e(report["recording_start_iso"])}. Reference: {e(ref["description"])}. Generated {e(report["generated_iso"])}.</p>
<h2>Line crossings</h2>
<p>Count error {c["count_error_pct"]:.1f} % against a target of {c["target_count_error_pct"]:g} %
(|counted &minus; reference| over every line and direction, divided by the reference total).
Crossings match one-to-one in time order within {c["tolerance_s"]:g} s.</p>
<table><tr><th>line</th><th>error / target</th><th>direction</th><th>reference</th><th>counted</th>
<th>matched</th><th>missed</th><th>extra</th><th>error</th></tr>
{"".join(rows)}
<tr><td class="l" colspan="3"><b>all lines</b></td><td>{t["reference"]}</td><td>{t["counted"]}</td>
<td>{t["matched"]}</td><td>{t["missed"]}</td><td>{t["extra"]}</td><td>{c["count_error_pct"]:.1f} %</td></tr></table>
<img alt="cumulative crossings over time, counted against the reference" src="data:image/png;base64,{png}">
<h2>Zone occupancy</h2>
{occ_html}
</body></html>
"""
