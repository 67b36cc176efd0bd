"""Filtered-frame reports: static HTML pages that open from disk, built from Jinja2 templates.

The pages are HTML with inline CSS and SVG (the per-video timeline is drawn from the data, no image);
the index has a small inline script that sorts and filters its video table, which reads the same
without it. The dataset plots are PNGs beside the HTML (matplotlib, Agg). The templates ship in
``prepare/templates``; every value they print is escaped.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path

import jinja2
import markupsafe
import numpy as np

from ..rules import reasons, segments
from ..rules.quality import REASONS

COLOURS = {"kept": "#b7e4b0", "no_keypoints": "#9e9e9e", "no_fit": "#8e6cc9", "bad_fit": "#333333",
           "deviation": "#e45756", "implausible": "#c96ca8", "short_segment": "#f2a541", "video_rejected": "#5b5b5b"}
# A deviation run by the part of the rule that fired (frames.csv's rule column).
RULE_COLOURS = {"deviation": "#e45756", "confidence": "#4c9be8", "both": "#9d1d20"}


def colour(reason: str, rule: str = "") -> str:
    return RULE_COLOURS.get(rule, COLOURS[reason]) if reason == "deviation" else COLOURS[reason]


# Characters that reorder or hide the text around them (bidirectional overrides, isolates and marks): a
# class name or message holding one is shown with the character named, e.g. "<U+202E>", not obeyed.
HIDDEN = re.compile("[\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")


def visible(value):
    """A value as the pages show it: text with its reordering characters named (then HTML-escaped)."""
    if isinstance(value, str) and not isinstance(value, markupsafe.Markup):
        return HIDDEN.sub(lambda m: f"<U+{ord(m.group()):04X}>", value)
    return value


@functools.cache
def _templates() -> jinja2.Environment:
    env = jinja2.Environment(loader=jinja2.PackageLoader("prepare", "templates"), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
                             finalize=visible)
    env.filters["num"] = lambda n: f"{int(n):,}"
    env.globals.update(colour=colour, COLOURS=COLOURS, RULE_PARTS=reasons.RULE_PARTS, REASONS=REASONS)
    return env


def render(template: str, **values) -> str:
    return _templates().get_template(template).render(**values)


def value_text(value) -> str:
    """A parameter as a person writes it: 1.5, true, Neck, RHip, LHip (not Python's repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(value_text(v) for v in value) or "(none)"
    if isinstance(value, dict):
        return ", ".join(f"{k} = {value_text(v)}" for k, v in value.items()) or "(none)"
    return "(none)" if value is None or value == "" else str(value)


def actions_text(actions: str, classes: dict[str, str]) -> list[str]:
    """A segment's actions ("code start end;...") as "c097 Sitting in a chair: frames 0–79 (80 frames)"."""
    return [f"{named(a.label, classes)}: {reasons.span(a.start, a.end)}" for a in segments.parse_actions(actions)]


def named(code: str, classes: dict[str, str]) -> str:
    return f"{code} {classes[code]}" if code in classes else code


def neighbours(order: list[str], dropped: dict[str, set[str]]) -> dict[str, dict]:
    """Per page, in ``order``: the previous and next page, and the next page with drops of each reason."""
    found, after = {}, {}
    for i in range(len(order) - 1, -1, -1):
        video = order[i]
        found[video] = {"previous": order[i - 1] if i else None, "next": order[i + 1] if i + 1 < len(order) else None,
                        "next_with": dict(after)}
        after.update(dict.fromkeys(dropped[video], video))
    return found


def pick_runs(runs: list[reasons.Run], cap: int) -> list[reasons.Run]:
    """The runs that get an overlay, at most ``cap``, in frame order: the longest run of each reason first
    (longest first), then the second longest of each, and so on."""
    rank = {}
    for reason in REASONS:
        mine = sorted((r for r in runs if r.reason == reason), key=lambda r: -r.length)
        rank.update({id(r): k for k, r in enumerate(mine)})
    turns = sorted(runs, key=lambda r: (rank[id(r)], -r.length, r.start))
    return sorted(turns[:cap], key=lambda r: r.start)


def _nice_step(span: float, ticks: int = 10) -> float:
    raw = span / ticks
    power = 10 ** math.floor(math.log10(raw)) if raw > 0 else 1
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


def _path(x: np.ndarray, y: np.ndarray) -> str:
    """An SVG path through the finite points, broken where y is not finite."""
    parts, pen = [], "M"
    for a, b in zip(x.tolist(), y.tolist()):  # Python floats: a tenth of the cost of NumPy's scalars, the same text
        if not math.isfinite(b):
            pen = "M"
            continue
        parts.append(f"{pen}{a:.1f},{b:.1f}")
        pen = "L"
    return " ".join(parts)


def timeline(median: np.ndarray, bad_joints: np.ndarray, runs: list[reasons.Run], tau: float, max_bad: int,
             joints: int, width: int = 1000) -> dict:
    """The geometry of a video's timeline (median deviation above, bad joints below, dropped runs as bands)."""
    frames = len(median)
    left, right, top_h, gap, bottom_h = 64, 12, 130, 14, 70
    plot_w = width - left - right
    x_of = lambda f: left + np.asarray(f, float) * plot_w / max(frames, 1)  # noqa: E731 (frame f spans [f, f+1))
    finite = median[np.isfinite(median)]
    ceiling = max(2 * tau, min(float(finite.max(initial=0)), 5 * tau))
    top_y = lambda v: 8 + top_h * (1 - np.clip(v, 0, ceiling) / ceiling)  # noqa: E731
    base = 8 + top_h + gap
    bottom_y = lambda n: base + bottom_h * (1 - np.asarray(n, float) / joints)  # noqa: E731
    centres = x_of(np.arange(frames) + 0.5)
    steps = " ".join(f"H{x:.1f} V{y:.1f}" for x, y in zip(x_of(np.arange(1, frames)).tolist(),
                                                          bottom_y(bad_joints[1:]).tolist()))
    bad_path = f"M{left},{bottom_y(bad_joints[0]):.1f} {steps} H{left + plot_w}" if frames else ""
    step = max(1, int(_nice_step(frames)))
    return {
        "width": width, "height": base + bottom_h + 30, "left": left, "right": left + plot_w,
        "top": 8, "top_bottom": 8 + top_h, "base": base, "bottom": base + bottom_h,
        "deviation_path": _path(centres, np.where(np.isfinite(median), top_y(median), np.nan)),
        "bad_path": bad_path, "tau_y": f"{top_y(tau):.1f}", "tau_label_y": f"{top_y(tau) - 3:.1f}",
        "tau": f"{tau:g}", "ceiling": f"{ceiling:.3g}",
        "clipped": bool(finite.size and finite.max() > ceiling),
        "max_bad_y": f"{bottom_y(max_bad):.1f}", "max_bad_label_y": f"{bottom_y(max_bad) - 3:.1f}",
        "max_bad": max_bad, "joints": joints,
        "bands": [{"x": f"{x_of(r.start):.1f}", "w": f"{x_of(r.end) - x_of(r.start):.1f}",
                   "colour": colour(r.reason, r.rule), "title": f"{r.frames}: {r.label}"}
                  for r in runs],
        "ticks": [(f"{x_of(f):.1f}", f) for f in range(0, frames + 1, step)],
    }


def index_page(**values) -> str:
    """The dataset's page (see templates/index.html for the values it takes)."""
    return render("index.html", **values)


def video_page(**values) -> str:
    """One video's page (see templates/video.html for the values it takes)."""
    return render("video.html", **values)


# Dataset plots: PNGs, drawn once per report (matplotlib is imported only here).

def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    matplotlib.rcParams["text.parse_math"] = False  # labels come from the data: "$x$" is text, not a formula
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=90, metadata={"Software": None})
    _pyplot().close(fig)


def histogram(values, path: Path, title: str, xlabel: str, bins=20) -> None:
    fig, ax = _pyplot().subplots(figsize=(5, 2.6), layout="constrained")
    ax.hist(values, bins=bins, color="#4c78a8", edgecolor="white")
    ax.set(title=title, xlabel=xlabel, ylabel="sequences")
    _save(fig, path)


def dry_run(now: dict, proposed: dict, path: Path, title: str) -> None:
    """Frames kept and dropped per reason by the filter as it ran (``now``) and with a proposed setting
    (``proposed``): the counts of two filter runs, side by side."""
    labels = ["kept", *REASONS]
    values = [[counts["frames_kept"], *(counts["frames_dropped"].get(r, 0) for r in REASONS)] for counts in (now, proposed)]
    fig, ax = _pyplot().subplots(figsize=(7, 3.2), layout="constrained")
    y = np.arange(len(labels))
    ax.barh(y - 0.2, values[0], height=0.4, color="#c9d6e8", label="as it ran")
    ax.barh(y + 0.2, values[1], height=0.4, color=[COLOURS[name] for name in labels], label="proposed")
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set(xlabel="frames", title=title)
    ax.legend(loc="lower right", fontsize=8)
    _save(fig, path)


def coverage(before: dict[str, int], after: dict[str, int], names: dict[str, str], path: Path, top: int = 30) -> None:
    """Frames per class annotated in the input, and kept in the shards (the classes with most frames)."""
    import textwrap
    codes = sorted(before, key=lambda c: -before[c])[:top]
    labels = [textwrap.fill(f"{c} {names.get(c, '')}", 38) for c in codes]  # Charades' names: 3 lines at most
    fig, ax = _pyplot().subplots(figsize=(8, 0.4 * len(codes) + 1.2), layout="constrained")
    y = np.arange(len(codes))
    ax.barh(y, [before[c] for c in codes], color="#c9d6e8", label="annotated")
    ax.barh(y, [after.get(c, 0) for c in codes], height=0.5, color="#4c78a8", label="kept")
    ax.set_yticks(y, labels, fontsize=8)  # a class's whole name, on more lines where it is long
    ax.invert_yaxis()
    ax.set(xlabel="frames", title="Frames per action class")
    ax.legend(loc="lower right", fontsize=8)
    _save(fig, path)
