"""The report of an adaptation session: report.md and report.html beside summary.json.

Per iteration: the weights (and where they came from), the proposer's observation, reasoning and
success criteria, the metrics and task score, the rejection reasons if any, the frame strip and the
MP4; on top, who proposed (a VLM, or the offline rule clearly marked as not one), the best
iteration and a plot of task score per iteration (score.png).
"""

from __future__ import annotations

import html
import math
import os
from pathlib import Path

from dexmpc.runtime.outputs import save_figure_atomic
from dexmpc.vlm.providers import redact
from dexmpc.vlm.schema import format_weights


def _fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else "-"
    return str(value)


def plot_scores(out_dir: Path, iterations: list[dict]) -> Path | None:
    """score.png: the task score per iteration and the best so far."""
    points = [(rec["iteration"], rec["score"]) for rec in iterations if rec.get("score") is not None]
    if not points:
        return None
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [p[0] for p in points]
    ys = [p[1] for p in points]
    best = [max(ys[: k + 1]) for k in range(len(ys))]
    fig, ax = plt.subplots(figsize=(5.0, 3.0), dpi=100)
    ax.plot(xs, ys, "o-", label="task score")
    ax.plot(xs, best, "--", color="gray", label="best so far")
    ax.set_xlabel("iteration")
    ax.set_ylabel("task score")
    ax.set_xticks(xs)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, out_dir / "score.png")
    finally:
        plt.close(fig)


def _header(summary: dict) -> list[tuple[str, str]]:
    proposer = summary["proposer"]
    label = proposer["label"]
    if not proposer.get("is_vlm") and "not a vision-language model" not in label.lower():
        label += " (NOT a vision-language model)"
    best = summary.get("best")
    rows = [
        ("task", f"{summary['task']}: \u201c{summary['description']}\u201d"),
        ("proposer", label),
        ("task score", summary["score_formula"]),
        ("best", f"iteration {best['iteration']}, score {_fmt(best['score'])}" if best else "-"),
        ("status", summary.get("stop_reason") or "running"),
        ("tokens used", str(summary.get("tokens_used", 0))),
        ("frames attached", f"{summary.get('frames_sent', 0)}{'' if proposer.get('is_vlm') else ' (not looked at)'}"),
    ]
    settings = summary["settings"]
    rows.append(
        (
            "runs",
            f"{settings['run_seconds']:g} s each, last {settings['video_seconds']:g} s filmed, "
            f"{settings['frames']} frames of {settings['frame_size'][0]}x{settings['frame_size'][1]} "
            f"{settings['image_format']} to the proposer",
        )
    )
    return rows


def _markdown(summary: dict, records: list[dict], plot: Path | None) -> str:
    out = [f"# Evolutionary Adaptation: {summary['task']}", ""]
    out += [f"- **{k}**: {v}" for k, v in _header(summary)]
    out.append("")
    if plot is not None:
        out += ["![task score per iteration](score.png)", ""]
    out += ["| iteration | score | accepted | weights source | " + " | ".join(_metric_names(records)) + " | ours (s) |"]
    out += ["|" + "---|" * (5 + len(_metric_names(records)))]
    for rec in records:
        metrics = [_fmt(rec["metrics"].get(k)) for k in _metric_names(records)]
        out.append(
            f"| {rec['iteration']} | {_fmt(rec['score'])} | {'yes' if rec['accepted'] else 'no'} | "
            f"{rec['weights_source']} | " + " | ".join(metrics) + f" | {_fmt(rec['timing'].get('ours_s'))} |"
        )
    out.append("")
    for rec in records:
        folder = f"iter_{rec['iteration']:03d}"
        out += [f"## Iteration {rec['iteration']}", ""]
        out.append(f"- **weights** ({rec['weights_source']}): `{format_weights(rec['weights'])}`")
        out.append(f"- **metrics**: {', '.join(f'{k}={_fmt(v)}' for k, v in rec['metrics'].items())}")
        out.append(f"- **score**: {_fmt(rec['score'])}")
        reply = rec.get("reply") or {}
        if reply.get("observation"):
            out.append(f"- **observation** (of the previous run): {reply['observation']}")
        if reply.get("previous_run_succeeded") is not None:
            out.append(f"- **previous run succeeded** (proposer's judgement): {reply['previous_run_succeeded']}")
        if reply.get("reasoning"):
            out.append(f"- **reasoning**: {reply['reasoning']}")
        if reply.get("success_criteria"):
            out.append("- **success criteria**: " + "; ".join(reply["success_criteria"]))
        if rec.get("rejection_reasons"):
            out.append("- **rejected**: " + "; ".join(rec["rejection_reasons"]))
        timing = rec.get("timing", {})
        out.append("- **wall time (s)**: " + ", ".join(f"{k}={_fmt(v)}" for k, v in timing.items()))
        if rec.get("strip"):
            out += ["", f"![frames of iteration {rec['iteration']}]({folder}/{rec['strip']})"]
        if rec.get("video"):
            out += ["", f"[video]({folder}/{rec['video']})"]
        out.append("")
    return "\n".join(out) + "\n"


def _metric_names(records: list[dict]) -> list[str]:
    names: list[str] = []
    for rec in records:
        names.extend(k for k in rec["metrics"] if k not in names and k != "duration_s")
    return names


def _html(summary: dict, records: list[dict], plot: Path | None) -> str:
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>Evolutionary Adaptation: {e(summary['task'])}</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}"
        "th{background:#eee}.k{font-weight:bold;text-align:left}.w{font-family:monospace;text-align:left}"
        "img.strip{max-width:100%}.rej{color:#a00}.notvlm{color:#a00;font-weight:bold}</style></head><body>",
        f"<h1>Evolutionary Adaptation: {e(summary['task'])}</h1>",
    ]
    if not summary["proposer"].get("is_vlm"):
        parts.append("<p class='notvlm'>Proposer: offline rule, not a vision-language model.</p>")
    parts.append("<table>")
    parts += [f"<tr><td class='k'>{e(k)}</td><td class='w'>{e(v)}</td></tr>" for k, v in _header(summary)]
    parts.append("</table>")
    if plot is not None:
        parts.append("<p><img src='score.png' alt='task score per iteration'></p>")
    names = _metric_names(records)
    parts.append("<table><tr><th>iteration</th><th>score</th><th>accepted</th><th>weights source</th>")
    parts += [f"<th>{e(n)}</th>" for n in names]
    parts.append("<th>ours (s)</th></tr>")
    for rec in records:
        cells = [rec["iteration"], _fmt(rec["score"]), "yes" if rec["accepted"] else "no", rec["weights_source"]]
        cells += [_fmt(rec["metrics"].get(n)) for n in names] + [_fmt(rec["timing"].get("ours_s"))]
        parts.append("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in cells) + "</tr>")
    parts.append("</table>")
    for rec in records:
        folder = f"iter_{rec['iteration']:03d}"
        reply = rec.get("reply") or {}
        parts.append(f"<h2>Iteration {rec['iteration']} &mdash; score {e(_fmt(rec['score']))}</h2><table>")
        rows = [
            (f"weights ({rec['weights_source']})", format_weights(rec["weights"])),
            ("metrics", ", ".join(f"{k}={_fmt(v)}" for k, v in rec["metrics"].items())),
            ("observation", reply.get("observation") or ""),
            ("previous run succeeded", _fmt(reply.get("previous_run_succeeded"))),
            ("reasoning", reply.get("reasoning") or ""),
            ("success criteria", "; ".join(reply.get("success_criteria") or [])),
            ("wall time (s)", ", ".join(f"{k}={_fmt(v)}" for k, v in rec.get("timing", {}).items())),
        ]
        parts += [f"<tr><td class='k'>{e(k)}</td><td class='w'>{e(v)}</td></tr>" for k, v in rows if v]
        if rec.get("rejection_reasons"):
            reasons = "<br>".join(e(r) for r in rec["rejection_reasons"])
            parts.append(f"<tr><td class='k'>rejected</td><td class='w rej'>{reasons}</td></tr>")
        parts.append("</table>")
        if rec.get("strip"):
            parts.append(f"<p><img class='strip' src='{folder}/{rec['strip']}' alt='frames'></p>")
        if rec.get("video"):
            parts.append(f"<p><a href='{folder}/{rec['video']}'>video</a></p>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report(out_dir: str | Path, summary: dict, records: list[dict]) -> tuple[Path, Path]:
    """Write report.md, report.html (and score.png); return the two report paths."""
    out_dir = Path(out_dir)
    plot = plot_scores(out_dir, records)
    md, page = out_dir / "report.md", out_dir / "report.html"
    for path, text in ((md, _markdown(summary, records, plot)), (page, _html(summary, records, plot))):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(redact(text), encoding="utf-8")
        os.replace(tmp, path)
    return md, page
