"""``ecjax report DIR``: one self-contained static HTML page per sweep (no server, no external assets).

    ecjax report results/my_sweep                  # -> results/my_sweep/report.html
    html = report("results/my_sweep")              # the page as a string

The page holds the sweep's name, grid and seeds, its config and provenance (package versions, git
commit, device, wall time), the summary table (:meth:`~ecjax.sweeps.result.SweepResult.summary` at
the final point: mean ± the t-interval half-width over seeds, criteria by name) and the figures as
embedded PNGs (:func:`ecjax.report.figures.curves_figure`, and the study's own ``figure.png`` where the
results folder has one).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html as _html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ecjax.report import figures

MAX_METRIC_COLUMNS = 14
MAX_VALUES_SHOWN = 12

_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;color:#222;
padding:0 1em;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}th,td{border:1px solid #ccc;padding:.25em .6em;
text-align:left;vertical-align:top}th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums;
white-space:nowrap}.scroll{max-height:40em;overflow:auto}.note{color:#666;font-size:.85em}
pre{background:#f7f7f7;padding:.6em;font-size:.8em;max-height:30em;overflow:auto}img{max-width:100%;
border:1px solid #eee}figure{margin:1em 0}figcaption{color:#555;font-size:.85em}
"""


def _e(x: Any) -> str:
    return _html.escape(str(x), quote=True)


def _fmt(x: Any) -> str:
    if isinstance(x, (float, np.floating)):
        return "nan" if not math.isfinite(float(x)) else f"{float(x):.4g}"
    return str(x)


def _table(header: list[str], rows: list[list[Any]], num: set[int] = frozenset(), cls: str = "") -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    num_cls = ' class="num"'
    body = "".join("<tr>" + "".join(f"<td{num_cls if j in num else ''}>{_e(c)}</td>"
                                    for j, c in enumerate(r)) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _img(png: bytes, alt: str, caption: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f'<figure><img alt="{_e(alt)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def grid_rows(result) -> list[list[Any]]:
    """One row per axis: name, zipped with, count, its values (labels; the first few of long axes)."""
    rows = []
    for block in result.grid.blocks:
        for a in block:
            texts = figures.value_labels(result, a.name)
            shown = ", ".join(texts[:MAX_VALUES_SHOWN]) + (f", … ({len(texts)} in all)" if len(texts) > MAX_VALUES_SHOWN else "")
            kind = "scalar" if a.is_scalar else f"array {list(a.values.shape[1:])} per value"
            zipped = ", ".join(b.name for b in block if b.name != a.name) or "—"
            rows.append([a.name, len(a), kind, zipped, shown])
    return rows


def summary_rows(result, level: float = 0.9) -> tuple[list[str], list[list[Any]], list[str]]:
    """``(header, rows, left out)``: per grid point, each metric's mean ± half-width at the final point."""
    steps = set(result.curves.values())
    curves = [m for m in figures.default_metrics(result) if m not in steps]
    scalars = [m for m in result.scalar_metrics if m not in steps]
    metrics = list(dict.fromkeys(curves + scalars))
    shown, left = metrics[:MAX_METRIC_COLUMNS], metrics[MAX_METRIC_COLUMNS:]
    summary = result.summary(metrics=shown, level=level, at="final") if shown else None
    ids = list(result.grid.names)
    labels = {n: figures.value_labels(result, n) for n in ids}
    if summary is None:
        return ids, [], left
    cols = [c for c in summary.columns if c not in ids and c != "n" and not c.endswith("_ci") and not c.endswith("_n")]
    header = ids + ["n"] + [f"{c} (final)" if c.split("[")[0] in curves else c for c in cols]
    rows = []
    first = {n: _first_index(result, n) for n in ids}
    for _, r in summary.iterrows():
        row = []
        for n in ids:
            v = r[n]
            row.append(labels[n][first[n][v]] if v in first[n] else v)
        row.append(int(r["n"]))
        for c in cols:
            mean, half = r[c], r.get(f"{c}_ci", float("nan"))
            cell = f"{_fmt(mean)} ± {_fmt(half)}" if math.isfinite(float(half)) else _fmt(mean)
            n_left = r.get(f"{c}_n", float("nan"))
            if isinstance(n_left, (int, float)) and math.isfinite(float(n_left)):
                cell += f" (n={int(n_left)})"
            row.append(cell)
        rows.append(row)
    return header, rows, left


def _first_index(result, name: str) -> dict:
    """``{summary's value of axis name: index}`` (what ``summary`` groups by: label, value or index)."""
    col = result.axis_column(name)
    out = {}
    for v, i in zip(col.tolist(), result.axis_index[name].tolist()):
        out.setdefault(v, i)
    return out


def provenance_rows(meta: dict, timing: dict) -> list[list[Any]]:
    git = meta.get("git") or {}
    dev = meta.get("device") or {}
    versions = meta.get("versions") or {}
    rows = [
        ["created (UTC)", meta.get("created_utc", "—")],
        ["git commit", f"{git.get('commit') or 'unknown'}{' (dirty working tree)' if git.get('dirty') else ''}"],
        ["device", f"{dev.get('platform', '?')} · {dev.get('device_kind', '?')} · {len(dev.get('devices') or [])} "
                   f"device(s) · {dev.get('cpu_count', '?')} CPUs · x64={dev.get('x64', '?')}" if dev else "—"],
        ["python", (meta.get("python") or {}).get("version", meta.get("python", "—")) if isinstance(meta.get("python"), dict)
         else meta.get("python", "—")],
        ["wall time", " · ".join(f"{k} {v:.1f}s" for k, v in timing.items() if isinstance(v, (int, float))) or "—"],
        ["command", " ".join(map(str, meta["argv"])) if isinstance(meta.get("argv"), list) else meta.get("argv", "—")],
        ["versions", ", ".join(f"{k} {v}" for k, v in versions.items() if v) or "—"],
    ]
    if "script_wall_s" in meta:
        rows.append(["script wall time", f"{meta['script_wall_s']:.1f}s"])
    return rows


def report(result_or_dir, *, level: float = 0.9, title: str | None = None) -> str:
    """The HTML page of a sweep (a :class:`~ecjax.sweeps.result.SweepResult` or a results folder)."""
    from ecjax.sweeps.stats import check_level

    level = check_level(level)
    folder = None
    if isinstance(result_or_dir, (str, Path)):
        folder = Path(result_or_dir)
        result = figures.load_dir(folder)
    else:
        result = result_or_dir
    meta = dict(result.metadata)
    name = title or result.name or (folder.name if folder else "sweep")
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{_e(name)} · ecjax report</title>"
             f"<style>{_CSS}</style></head><body>", f"<h1>{_e(name)}</h1>"]
    seeds = meta.get("seeds")
    n_seeds = len(seeds) if isinstance(seeds, list) else len(np.unique(result.seeds))
    parts.append(f"<p>{len(result)} agents: {result.grid.size} grid point(s) × {n_seeds} seed(s)"
                 f"{' · ' + _e(meta['experiment']) if meta.get('experiment') else ''}"
                 f"{' · read from ' + _e(folder) if folder else ''}. Intervals: {level:.0%} t-intervals over seeds "
                 "(mean ± half-width; NaNs, e.g. evaluations with no finished episode, left out).</p>")
    # grid
    parts.append("<h2>Grid</h2>")
    parts.append(_table(["axis", "values", "kind", "zipped with", "values (labels)"], grid_rows(result), {1}, "grid"))
    if isinstance(seeds, list):
        parts.append(f"<p class=\"note\">seeds: {_e(', '.join(map(str, seeds[:20])))}{' …' if len(seeds) > 20 else ''}</p>")
    # summary
    parts.append(f"<h2>Summary (final point; mean ± {level:.0%} t-interval half-width)</h2>")
    try:
        header, rows, left = summary_rows(result, level)
        num = set(range(len(result.grid.names), len(header)))
        parts.append(f'<div class="scroll">{_table(header, rows, num, "summary")}</div>')
        if left:
            parts.append(f"<p class=\"note\">not shown (see <code>ecjax show --metrics</code>): {_e(', '.join(left))}</p>")
    except ValueError as e:
        parts.append(f"<p class=\"note\">no summary: {_e(e)}</p>")
    # figures
    parts.append("<h2>Figures</h2>")
    try:
        fig = figures.curves_figure(result, level=level)
        lay = fig.ecjax
        cap = (f"ecjax plot: {', '.join(lay['rows'])} against {figures.xlabel_of(result, lay['rows'][0].split('[')[0])}; "
               f"hue {lay['hue']}; mean and {level:.0%} t-interval over seeds.")
        if lay["skipped"]:
            cap += f" Not curves, left out: {', '.join(lay['skipped'])}."
        parts.append(_img(figures.png_bytes(fig, dpi=100), "learning curves", cap))
    except ValueError as e:
        parts.append(f"<p class=\"note\">no curve figure: {_e(e)}</p>")
    if folder is not None and (folder / "figure.png").is_file() and _listed(folder, "figure.png"):
        parts.append(_img((folder / "figure.png").read_bytes(), "the study's figure",
                          "the study's own figure (figure.png, checked against the manifest)"))
    # config and provenance
    parts.append("<h2>Provenance</h2>")
    parts.append(_table(["", ""], provenance_rows(meta, dict(result.timing)), cls="provenance"))
    parts.append("<h2>Config</h2>")
    parts.append(f"<details><summary>the learner's config (as saved)</summary><pre>"
                 f"{_e(json.dumps(meta.get('config', {}), indent=1, default=str))}</pre></details>")
    skip = {"config", "versions", "git", "device", "python", "argv", "created_utc", "name", "rows", "seeds", "metrics"}
    extra = {k: v for k, v in meta.items() if k not in skip}
    if extra:
        parts.append(f"<details><summary>other metadata ({_e(', '.join(extra))})</summary><pre>"
                     f"{_e(json.dumps(extra, indent=1, default=str))}</pre></details>")
    parts.append(f"<p class=\"note\">written by ecjax report at {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} "
                 "UTC; self-contained: no scripts, no external files.</p></body></html>")
    return "\n".join(parts)


def _listed(folder: Path, name: str) -> bool:
    """Whether the folder's manifest lists ``name`` (load verified every listed file)."""
    try:
        return name in json.loads((folder / "manifest.json").read_text()).get("files", {})
    except (OSError, ValueError):
        return False


# ------------------------------------------------------------------------------------------- command
def add_parser(sub) -> None:
    """Adds ``ecjax report`` to the ``ecjax`` command's subparsers."""
    p = sub.add_parser("report", help="a self-contained HTML page of a sweep -> RESULTS_DIR/report.html",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("results", metavar="RESULTS_DIR")
    p.add_argument("--level", type=float, default=0.9, help="t-interval level over seeds (default 0.9)")
    p.add_argument("--out", default=None, help="output file (default: RESULTS_DIR/report.html)")
    p.set_defaults(fn=cmd_report)


def cmd_report(args) -> int:
    figures.load_dir(args.results)  # RESULTS_DIR checked before anything else
    out = figures.out_path(args.out, args.results, "report.html")
    try:
        page = report(args.results, level=args.level)
    except ValueError as e:
        raise ValueError(str(e).replace("argument 'level'", "argument --level")) from None
    figures.write_bytes(page.encode("utf-8"), out)
    print(f"-> {out} ({len(page) / 1024:.0f} KiB, self-contained)")
    return 0
