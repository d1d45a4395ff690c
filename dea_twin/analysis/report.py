"""Tables, CSV and JSON of sweep and map results (schema: :data:`.sweep.METRIC_KEYS`)."""
from __future__ import annotations

import csv
import json
import math
from typing import Iterable, TextIO

from .sweep import METRIC_KEYS

__all__ = ["rows_to_csv", "rows_to_json", "format_table", "json_safe"]


def json_safe(v):
    """NaN/inf become None (JSON has no NaN); lists recursively."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v


def _csv_cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (list, tuple)):
        return ";".join(repr(float(x)) for x in v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def rows_to_csv(rows: Iterable[dict], out: TextIO, keys=METRIC_KEYS) -> None:
    """One header line of `keys`, one line per row; lists joined with ';', missing values empty."""
    w = csv.writer(out, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow([_csv_cell(r.get(k)) for k in keys])


def rows_to_json(rows: Iterable[dict], meta: dict, out: TextIO, keys=METRIC_KEYS) -> None:
    doc = dict(meta)
    doc["results"] = [{k: json_safe(r.get(k)) for k in keys} for r in rows]
    json.dump(doc, out, indent=2)
    out.write("\n")


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return format(v, spec)


def format_table(rows: Iterable[dict]) -> str:
    """The sweep as a fixed-width text table."""
    head = (f"{'f (Hz)':>8} {'amp p-p':>9} {'lag (deg)':>9} {'area (V)':>9} {'width':>8} "
            f"{'mean λ':>8} {'max|μ|':>9} {'settle (s)':>11} {'residual':>9}  verdict")
    lines = [head, "-" * len(head)]
    for r in rows:
        mu = max(r["floquet_abs"]) if r.get("floquet_abs") else None
        st = _fmt(r.get("settle_time_s"), ".4g")
        if r.get("settle_extrapolated"):
            st = "~" + st
        lines.append(f"{r['freq_hz']:>8g} {_fmt(r['amplitude_pp'], '.5f'):>9} "
                     f"{_fmt(r['phase_lag_deg'], '.2f'):>9} {_fmt(r['loop_area_V'], '.1f'):>9} "
                     f"{_fmt(r['loop_width_mid'], '.5f'):>8} {_fmt(r['mean_lambda'], '.5f'):>8} "
                     f"{_fmt(mu, '.4g'):>9} {st:>11} {_fmt(r['residual'], '.1e'):>9}  {r['verdict']}")
    return "\n".join(lines)
