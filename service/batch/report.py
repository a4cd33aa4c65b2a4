"""`amr batch ... --report report.html`: one self-contained HTML page of a batch run.

The page needs nothing but a browser: no network, no file beside it (it can be mailed or opened
offline). It holds

    the map      the placed scans merged in the first scan's frame, drawn top-down on a 2D
                 canvas by the page's own JavaScript (pan: drag, zoom: wheel), with the scan
                 positions and the trajectory; subsampled for display (MAX_DISPLAY_POINTS)
    the pairs    a table (source, target, registered, confidence, time) with the failed and
                 not-registered pairs marked, and an inline SVG plot of the confidence per pair
                 with the bundle's registered threshold

A plain batch places the scans by chaining its consecutive pairs (`chain_to_first_frame`, up to
the first missing or failed one); a `--map` batch by its optimised poses (poses.json). The data
are embedded as JSON (points as base64 little-endian float32) in a
`<script type="application/json" id="report-data">` block; the body's `data-` attributes and
the rows' `data-registered` / `data-confidence` hold the counts and values for scripts, and
`document.body.dataset.ready` becomes "1" once the canvas is drawn.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import AmrError, InputError, OptionsError
from ..geometry import apply, grid_subsample, random_subset
from ..io import DepthCamera, read_point_cloud, write_atomically
from .plan import PlannedPair, discover_scans
from .results import chain_to_first_frame, read_results

# Points the page draws at most: a seeded random choice of the merged cloud beyond this.
MAX_DISPLAY_POINTS = 50_000
DISPLAY_SEED = 0
TEMPLATE = "report_template.html"
PLACEHOLDERS = ("title", "body_attributes", "heading", "facts", "notes", "cloud_note", "plot", "table", "data")


@dataclass
class DisplayCloud:
    """The points the page draws (float32 (n, 3), in the first scan's frame) and the scan each
    came from; merged: the points of the merged cloud they were chosen from; read: the points
    of the scans read; voxel: the grid the scans and their union were downsampled at (None:
    not downsampled); unreadable: scan name -> why it could not be read."""

    points: np.ndarray
    labels: np.ndarray
    merged: int
    read: int
    voxel: float | None
    unreadable: dict[str, str] = field(default_factory=dict)


def check_report_path(report: Path | str) -> Path:
    """The report's path, refused (OptionsError) before a batch runs when it is not an .html
    file's: the name keeps it from being a results file, a scan or a folder."""
    report = Path(report)
    if report.suffix.lower() not in (".html", ".htm"):
        raise OptionsError(f"the report is an HTML page: name it .html (got {report})")
    if report.is_dir():
        raise OptionsError(f"{report} is a folder: give the report's file name")
    return report


def display_cloud(scans: Sequence[Path], poses: Sequence[np.ndarray | None], voxel: float | None,
                  camera: DepthCamera | None = None, max_points: int = MAX_DISPLAY_POINTS,
                  seed: int = DISPLAY_SEED) -> DisplayCloud:
    """The placed scans (pose not None) moved into the world frame, each and their union
    downsampled at voxel as the merged cloud is, then at most max_points of them (seeded)."""
    moved, labels, read, unreadable = [], [], 0, {}
    for index, (scan, pose) in enumerate(zip(scans, poses, strict=True)):
        if pose is None:
            continue
        try:
            points = read_point_cloud(scan, camera=camera)
        except (InputError, OSError) as exc:  # the page says so; the other scans are still drawn
            unreadable[scan.name] = str(exc)
            continue
        read += len(points)
        points = apply(pose, points)
        if voxel is not None and len(points):
            points = grid_subsample(points, voxel)
        moved.append(points)
        labels.append(np.full(len(points), index, dtype=np.int64))
    if not moved:
        return DisplayCloud(np.zeros((0, 3), np.float32), np.zeros(0, np.int64), 0, read, voxel, unreadable)
    points, label = np.concatenate(moved), np.concatenate(labels)
    if voxel is not None and len(points):
        points, inverse = grid_subsample(points, voxel, return_inverse=True)
        merged_label = np.empty(len(points), dtype=np.int64)
        merged_label[inverse] = label  # a voxel several scans share shows one of them
        label = merged_label
    merged = len(points)
    keep = random_subset(merged, max_points, seed)
    if keep is not None:
        points, label = points[keep], label[keep]
    return DisplayCloud(points.astype(np.float32), label, merged, read, voxel, unreadable)


def registered_threshold(bundle: Path | str | None, records: Iterable[dict]) -> float | None:
    """The registered threshold of the bundle's flag that judged the results, when they are that
    bundle's (same model name and version), one flag judged them all (the calibration has one per
    kind of result: with or without viewpoints, default search or not) and every verdict is on the
    right side of it; else None (no line is drawn)."""
    from ..runtime.bundle import DEFAULT_BUNDLE, load_manifest
    from ..runtime.runtime import load_calibration

    directory = Path(bundle) if bundle is not None else DEFAULT_BUNDLE
    try:
        manifest = load_manifest(directory, verify=False)
        calibration = load_calibration(directory, manifest)
    except AmrError:
        return None
    if calibration is None:
        return None
    thresholds = set()
    for record in records:
        if "error" in record:
            continue
        model = record.get("model") or {}
        if model and (model.get("name"), model.get("version")) != (manifest.name, manifest.version):
            return None
        confidence, registered = record.get("confidence"), record.get("registered")
        if confidence is None or registered is None:
            continue
        features = {name: value for name, value in (record.get("quality") or {}).items() if value is not None}
        threshold = float(calibration.flag_for(features).threshold)
        if (confidence >= threshold) != registered:
            return None
        thresholds.add(threshold)
    if not thresholds:
        return float(calibration.registered_threshold)
    return thresholds.pop() if len(thresholds) == 1 else None


def _scan_order(names: Sequence[str]):
    position = {name: index for index, name in enumerate(names)}

    def key(record: dict) -> tuple:
        return (position.get(record.get("source"), len(names)), position.get(record.get("target"), len(names)),
                str(record.get("id")))
    return key


def _status(record: dict) -> str:
    if "error" in record:
        return "failed"
    registered = record.get("registered")
    return "unknown" if registered is None else "registered" if registered else "not-registered"


def _seconds(record: dict) -> float | None:
    seconds = (record.get("timings") or {}).get("total_s")
    return None if seconds is None else float(seconds)


def _pair_rows(records: Sequence[dict], fates: dict[str, str] | None) -> str:
    rows = []
    for number, record in enumerate(records, 1):
        status = _status(record)
        confidence, seconds = record.get("confidence"), _seconds(record)
        if status == "failed":
            error = record["error"]
            verdict = f"failed: {error.get('code', 'error')}: {error.get('message', '')}"
        else:
            verdict = {"registered": "registered", "not-registered": "not registered",
                       "unknown": "no verdict"}[status]
        attributes = {
            "class": f"pair {status}", "data-pair-id": str(record.get("id")),
            "data-registered": "null" if status in ("failed", "unknown") else str(bool(record["registered"])).lower(),
            "data-confidence": "null" if confidence is None else repr(float(confidence)),
            "data-seconds": "null" if seconds is None else repr(seconds),
        }
        cells = [str(number), str(record.get("source", "")), str(record.get("target", "")), verdict,
                 "—" if confidence is None else f"{confidence:.3f}", "—" if seconds is None else f"{seconds:.3f}"]
        classes = ["num", "", "", "verdict", "num confidence", "num seconds"]
        if fates is not None:
            cells.append(fates.get(str(record.get("id")), "—"))
            classes.append("fate")
        row = "".join(f'<td class="{cls}">{html.escape(cell)}</td>' if cls else f"<td>{html.escape(cell)}</td>"
                      for cls, cell in zip(classes, cells, strict=True))
        rows.append("<tr " + " ".join(f'{k}="{html.escape(v)}"' for k, v in attributes.items()) + f">{row}</tr>")
    head = ["#", "source", "target", "registered", "confidence", "time (s)"] + (["map edge"] if fates is not None else [])
    return ('<table id="pairs"><thead><tr>' + "".join(f"<th>{h}</th>" for h in head) + "</tr></thead><tbody>"
            + "\n".join(rows) + "</tbody></table>")


def _confidence_plot(records: Sequence[dict], threshold: float | None) -> str:
    """An inline SVG: confidence (0..1) per pair in table order; failed pairs as crosses at 0."""
    if not records:
        return '<p class="muted">no pairs</p>'
    if all(r.get("confidence") is None for r in records if "error" not in r) and threshold is None:
        note = '<p class="muted">the results carry no confidence (the bundle has no calibration)</p>'
    else:
        note = ""
    width, height, left, right, top, bottom = 960, 240, 44, 16, 14, 30
    plot_w, plot_h = width - left - right, height - top - bottom
    step = plot_w / max(len(records), 1)

    def x(index: int) -> float:
        return left + (index + 0.5) * step

    def y(value: float) -> float:
        return top + (1.0 - value) * plot_h

    parts = [f'<svg id="confidence-plot" viewBox="0 0 {width} {height}" role="img" '
             f'aria-label="confidence per pair">']
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        parts.append(f'<line class="grid" x1="{left}" x2="{width - right}" y1="{y(tick):.1f}" y2="{y(tick):.1f}"/>'
                     f'<text class="tick" x="{left - 6}" y="{y(tick) + 4:.1f}" text-anchor="end">{tick:g}</text>')
    if threshold is not None:
        parts.append(f'<line id="threshold-line" class="threshold" data-threshold="{threshold!r}" x1="{left}" '
                     f'x2="{width - right}" y1="{y(threshold):.1f}" y2="{y(threshold):.1f}"/>'
                     f'<text class="threshold-label" x="{width - right - 4}" y="{y(threshold) + 14:.1f}" '
                     f'text-anchor="end">registered at ≥ {threshold:.3f}</text>')
    radius = max(1.5, min(5.0, step / 3))
    for index, record in enumerate(records):
        status, confidence = _status(record), record.get("confidence")
        label = html.escape(f"{record.get('id')}: " + (status if confidence is None else f"{confidence:.3f} ({status})"))
        if status == "failed" or confidence is None:
            cx, cy, d = x(index), y(0.0) - 1, radius + 1
            parts.append(f'<path class="mark {status}" d="M{cx - d:.1f},{cy - d:.1f}L{cx + d:.1f},{cy + d:.1f}'
                         f'M{cx - d:.1f},{cy + d:.1f}L{cx + d:.1f},{cy - d:.1f}"><title>{label}</title></path>')
        else:
            parts.append(f'<circle class="mark {status}" cx="{x(index):.1f}" cy="{y(float(confidence)):.1f}" '
                         f'r="{radius:.1f}"><title>{label}</title></circle>')
    parts.append(f'<text class="tick" x="{left + plot_w / 2:.0f}" y="{height - 6}" text-anchor="middle">'
                 f'pair (table order, 1–{len(records)})</text></svg>')
    return note + "".join(parts)


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def _embedded_json(data: Any) -> str:
    """JSON that cannot end its <script> block: every <, > and & as a \\u escape (so no `</`)."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _position(pose: np.ndarray | None) -> list[float] | None:
    return None if pose is None else [float(v) for v in np.asarray(pose)[:3, 3]]


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _cloud_note(cloud: DisplayCloud, placed: int) -> str:
    shown = len(cloud.points)
    if cloud.merged == 0:
        return "No points to draw: no scan could be placed and read."
    grid = (f"each scan and their union voxel-downsampled at {cloud.voxel:g}" if cloud.voxel is not None
            else "not downsampled")
    if shown < cloud.merged:
        return (f"Subsampled for display: {shown:,} of the {cloud.merged:,} points of the merged cloud "
                f"(a seeded random choice), which holds {placed} scan(s) and {cloud.read:,} points read, {grid}.")
    return (f"Subsampled for display: all {shown:,} points of the merged cloud, which holds {placed} scan(s) "
            f"and {cloud.read:,} points read, {grid}.")


def write_report(path: Path | str, records: Iterable[dict], scan_names: Sequence[str],
                 poses: Sequence[np.ndarray | None], cloud: DisplayCloud, *, title: str = "amr batch report",
                 threshold: float | None = None, facts: Sequence[tuple[str, str]] = (),
                 notes: Sequence[str] = (), fates: dict[str, str] | None = None,
                 chained: Sequence[np.ndarray | None] | None = None, view: str = "xy") -> Path:
    """Writes the page atomically to path: the pairs (batch results lines, shown in scan order),
    the scans placed by poses (world_from_scan 4x4, None: not placed) and the cloud drawn;
    chained: a second trajectory drawn dashed (a map's chained poses); fates: pair id -> the
    map edge's fate. Returns the path."""
    path = check_report_path(path)
    records = sorted(records, key=_scan_order(scan_names))
    if view not in ("xy", "xz", "yz"):
        raise OptionsError(f"view must be xy, xz or yz, got {view!r}")
    counts = {status: sum(_status(r) == status for r in records)
              for status in ("registered", "not-registered", "failed", "unknown")}
    placed = sum(pose is not None for pose in poses)
    label_dtype = np.uint16 if len(scan_names) < 2**16 else np.uint32
    data = {
        "title": title, "view": view, "threshold": threshold,
        "scans": [{"name": name, "position": _position(pose),
                   "chained": None if chained is None else _position(chained[index])}
                  for index, (name, pose) in enumerate(zip(scan_names, poses, strict=True))],
        "cloud": {"shown": len(cloud.points), "merged": cloud.merged, "read": cloud.read, "voxel": cloud.voxel,
                  "xyz": _b64(cloud.points.astype("<f4")),
                  "scan": _b64(cloud.labels.astype(np.dtype(label_dtype).newbyteorder("<"))),
                  "scan_dtype": np.dtype(label_dtype).name},
        "pairs": [{"id": r.get("id"), "source": r.get("source"), "target": r.get("target"),
                   "registered": None if "error" in r else r.get("registered"),
                   "confidence": _finite(r.get("confidence")), "seconds": _seconds(r),
                   "error": r.get("error")} for r in records],
    }
    body = {"data-pairs": len(records), "data-registered": counts["registered"],
            "data-not-registered": counts["not-registered"], "data-failed": counts["failed"],
            "data-no-verdict": counts["unknown"], "data-scans": len(scan_names), "data-placed": placed,
            "data-points-shown": len(cloud.points), "data-points-merged": cloud.merged}
    facts = [("scans", f"{len(scan_names)} ({placed} placed)"), ("pairs", str(len(records))),
             ("registered", str(counts["registered"])), ("not registered", str(counts["not-registered"])),
             ("failed", str(counts["failed"])), *([("no verdict", str(counts["unknown"]))] if counts["unknown"] else []),
             *facts, ("written", datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC"))]
    notes = [*notes, *(f"{name} could not be read: {why}" for name, why in cloud.unreadable.items())]
    values = {
        "title": html.escape(title),
        "body_attributes": " ".join(f'{k}="{v}"' for k, v in body.items()),
        "heading": html.escape(title),
        "facts": "".join(f'<div class="fact"><dt>{html.escape(k)}</dt><dd id="fact-{html.escape(k.replace(" ", "-"))}">'
                         f"{html.escape(v)}</dd></div>" for k, v in facts),
        "notes": "".join(f'<p class="note">{html.escape(note)}</p>' for note in notes),
        "cloud_note": html.escape(_cloud_note(cloud, placed - len(cloud.unreadable))),
        "plot": _confidence_plot(records, threshold),
        "table": _pair_rows(records, fates),
        "data": _embedded_json(data),
    }
    template = files(__package__).joinpath(TEMPLATE).read_text(encoding="utf-8")
    if sorted(re.findall(r"\{\{(\w+)\}\}", template)) != sorted(PLACEHOLDERS):
        raise RuntimeError(f"{TEMPLATE} must hold each of {PLACEHOLDERS} once")  # a broken package
    # one pass, so that a value holding "{{...}}" (a folder's name) is not substituted again
    page = re.sub(r"\{\{(\w+)\}\}", lambda match: values[match.group(1)], template)
    write_atomically(path, page.encode("utf-8"))
    return path


def _voxel(summaries: Iterable[dict | None], records: Iterable[dict]) -> float | None:
    for summary in summaries:
        scale = (summary or {}).get("scale") or {}
        if scale.get("voxel_size"):
            return float(scale["voxel_size"])
    for record in records:
        scale = record.get("scale") or {}
        if scale.get("voxel_size"):
            return float(scale["voxel_size"])
    return None


def _model(records: Iterable[dict]) -> str | None:
    for record in records:
        model = record.get("model")
        if model:
            return " ".join(str(model[k]) for k in ("name", "version") if model.get(k))
    return None


def _run_facts(voxel: float | None, records: Sequence[dict], seconds: float | None) -> list[tuple[str, str]]:
    facts = []
    model = _model(records)
    if model:
        facts.append(("model", model))
    if voxel is not None:
        facts.append(("voxel", f"{voxel:g}"))
    if seconds is not None:
        facts.append(("this run", f"{seconds:.1f} s"))
    return facts


def report_batch(path: Path | str, scan_dir: Path | str, results: Path | str, summary: dict | None = None,
                 bundle: Path | str | None = None, camera: DepthCamera | None = None,
                 max_points: int = MAX_DISPLAY_POINTS) -> Path:
    """The report of a plain batch: every line of its results file, and the scans the
    consecutive pairs chain into the first scan's frame (summary: `BatchSummary.to_dict()`)."""
    scans = discover_scans(Path(scan_dir))
    names = [scan.name for scan in scans]
    records = list(read_results(Path(results)).values())
    to_first, broken = chain_to_first_frame(names, {r["id"]: r for r in records})
    poses: list[np.ndarray | None] = [*to_first, *([None] * len(broken))]
    voxel = _voxel([summary], records)
    cloud = display_cloud(scans, poses, voxel, camera, max_points)
    notes = []
    if broken:
        pair = PlannedPair(names[len(to_first) - 1], broken[0]).id
        notes.append(f"The chain of consecutive pairs stops at {pair} (missing or failed): "
                     f"{len(broken)} scan(s) from {broken[0]} on are not placed.")
    facts = [("scan folder", str(scan_dir)), ("results", str(results)),
             *_run_facts(voxel, records, (summary or {}).get("seconds"))]
    return write_report(path, records, names, poses, cloud, title="amr batch report",
                        threshold=registered_threshold(bundle, records), facts=facts,
                        notes=["Scans placed by chaining the consecutive pairs into the first scan's frame.", *notes])


def report_map(path: Path | str, scan_dir: Path | str, map_dir: Path | str, summary: dict | None = None,
               bundle: Path | str | None = None, camera: DepthCamera | None = None,
               max_points: int = MAX_DISPLAY_POINTS) -> Path:
    """The report of `amr batch --map`: the pairs of map_dir/pairs.jsonl with their edges' fates,
    the scans placed by the optimised poses (the chained ones drawn dashed) (summary:
    `MapSummary.to_dict()`, else map_dir/summary.json)."""
    map_dir = Path(map_dir)
    poses_path = map_dir / "poses.json"
    if not poses_path.is_file():
        raise InputError(f"{map_dir} holds no poses.json: not a finished map")
    scans = discover_scans(Path(scan_dir))
    names = [scan.name for scan in scans]
    placed = json.loads(poses_path.read_text())

    def pose_list(key: str) -> list[np.ndarray | None]:
        table = placed.get(key) or {}
        return [None if table.get(name) is None else np.asarray(table[name], dtype=np.float64) for name in names]

    poses, chained = pose_list("poses"), pose_list("chained_poses")
    records = list(read_results(map_dir / "pairs.jsonl").values())
    fates = {}
    edges = map_dir / "edges.jsonl"
    if edges.is_file():
        for line in edges.read_text().splitlines():
            if line.strip():
                edge = json.loads(line)
                fates[PlannedPair(edge["source"], edge["target"]).id] = edge["fate"]
    for record in records:  # an edge that failed has no line in edges.jsonl
        fates.setdefault(record["id"], "failed" if "error" in record else "—")
    if summary is None and (map_dir / "summary.json").is_file():
        summary = json.loads((map_dir / "summary.json").read_text())
    summary = summary or {}
    voxel = _voxel(summary.get("batch") or [], records)
    cloud = display_cloud(scans, poses, voxel, camera, max_points)
    facts = [("scan folder", str(scan_dir)), ("map", str(map_dir))]
    if summary.get("edges") is not None:
        facts.append(("edges kept", f"{summary.get('kept')} of {summary.get('edges')} "
                                    f"({summary.get('pruned')} pruned, {summary.get('untrusted')} untrusted)"))
    facts += _run_facts(voxel, records, summary.get("seconds"))
    notes = ["Scans placed by the optimised pose graph (poses.json); the dashed line is the chain of "
             "consecutive pairs, for comparison."]
    unconnected = placed.get("unconnected") or []
    if unconnected:
        notes.append(f"{len(unconnected)} scan(s) no kept edge connects are not placed: {', '.join(unconnected)}.")
    return write_report(path, records, names, poses, cloud, title="amr batch --map report",
                        threshold=registered_threshold(bundle, records), facts=facts, notes=notes, fates=fates,
                        chained=chained)
