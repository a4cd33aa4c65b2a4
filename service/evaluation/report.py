"""Summaries and the printed table of an evaluation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .runner import PairResult

# Overlap bins as fractions, lower bound inclusive: <15, 15-20, 20-25, 25-30, 30-50, >50%.
OVERLAP_BIN_EDGES = (0.0, 0.15, 0.20, 0.25, 0.30, 0.50, 1.0 + 1e-9)
OVERLAP_BIN_LABELS = ("<15%", "15-20%", "20-25%", "25-30%", "30-50%", ">50%")


@dataclass(frozen=True)
class FamilySummary:
    name: str
    recall: float
    rre_median_deg: float
    rte_median: float
    num_success: int


@dataclass(frozen=True)
class Summary:
    num_pairs: int
    num_errors: int
    primary: str
    families: tuple[FamilySummary, ...]
    overlap_bins: tuple[tuple[str, int, float], ...]  # (label, pairs, recall under the primary family)
    time_median_s: float
    time_p90_s: float

    def family(self, name: str) -> FamilySummary:
        return next(f for f in self.families if f.name == name)

    def to_json(self) -> dict:
        def clean(value):
            return None if isinstance(value, float) and not math.isfinite(value) else value

        return {
            "num_pairs": self.num_pairs,
            "num_errors": self.num_errors,
            "primary": self.primary,
            "families": [{k: clean(v) for k, v in vars(f).items()} for f in self.families],
            "overlap_bins": [
                {"bin": label, "pairs": n, "recall": clean(recall)} for label, n, recall in self.overlap_bins
            ],
            "time_median_s": clean(self.time_median_s),
            "time_p90_s": clean(self.time_p90_s),
        }


def _median(values) -> float:
    values = [v for v in values if math.isfinite(v)]
    return float(np.median(values)) if values else math.nan


def summarise(rows: list[PairResult], family_names: list[str], primary: str) -> Summary:
    """Recall and median errors of successes per family, recall per overlap bin, time percentiles."""
    if primary not in family_names:
        raise ValueError(f"primary family {primary!r} is not among {family_names}")
    families = []
    for name in family_names:
        ok = [r for r in rows if r.success.get(name, False)]
        families.append(
            FamilySummary(
                name,
                len(ok) / len(rows) if rows else math.nan,
                _median(r.rre_deg for r in ok),
                _median(r.rte for r in ok),
                len(ok),
            )
        )
    bins = []
    overlaps = np.array([math.nan if r.overlap is None else r.overlap for r in rows])
    for label, low, high in zip(OVERLAP_BIN_LABELS, OVERLAP_BIN_EDGES[:-1], OVERLAP_BIN_EDGES[1:], strict=True):
        members = [r for r, o in zip(rows, overlaps, strict=True) if low <= o < high]
        recall = sum(r.success[primary] for r in members) / len(members) if members else math.nan
        bins.append((label, len(members), recall))
    times = np.array([r.time_s for r in rows])
    return Summary(
        num_pairs=len(rows),
        num_errors=sum(r.error is not None for r in rows),
        primary=primary,
        families=tuple(families),
        overlap_bins=tuple(bins),
        time_median_s=float(np.median(times)) if len(times) else math.nan,
        time_p90_s=float(np.percentile(times, 90)) if len(times) else math.nan,
    )


def _pct(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{100 * value:5.1f}%"


def _num(value: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(value) else f"{value:.{digits}g}"


def summary_line(summary: Summary) -> str:
    """The one-line summary scripts parse: RR under the primary family and medians of its successes."""
    primary = summary.family(summary.primary)
    return (
        f"RR={primary.recall:.4f} RRE_med={primary.rre_median_deg:.4g} RTE_med={primary.rte_median:.4g} "
        f"n={summary.num_pairs} median_s={summary.time_median_s:.4g}"
    )


def format_table(summary: Summary, title: str, thresholds: dict[str, str]) -> str:
    """The human-readable table; `thresholds` describes each family's bounds as text. Ends with summary_line."""
    lines = [title, ""]
    lines.append(f"{'family':<18} {'thresholds':<28} {'RR':>7} {'ok':>5} {'RRE_med(deg)':>13} {'RTE_med':>9}")
    for f in summary.families:
        lines.append(
            f"{f.name:<18} {thresholds.get(f.name, ''):<28} {_pct(f.recall):>7} {f.num_success:>5} "
            f"{_num(f.rre_median_deg):>13} {_num(f.rte_median):>9}"
        )
    lines += ["", f"RR by overlap ({summary.primary}):"]
    lines.append(f"{'overlap':<8} {'pairs':>6} {'RR':>7}")
    for label, n, recall in summary.overlap_bins:
        lines.append(f"{label:<8} {n:>6} {_pct(recall):>7}")
    lines += [
        "",
        f"time per pair: median {_num(summary.time_median_s)} s, p90 {_num(summary.time_p90_s)} s; "
        f"errors: {summary.num_errors} of {summary.num_pairs}",
        summary_line(summary),
    ]
    return "\n".join(lines)
