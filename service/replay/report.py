"""The replay report: a per-file table for people and one JSON line for machines."""

from __future__ import annotations

import json
import math

from .run import FileReport

JSON_KEYS = ("path", "duration_s", "samples_used", "samples_skipped", "resets", "rmse_vs_log_mps",
             "rmse_vs_truth_mps", "kf_cv_rmse_vs_log_mps", "converge_s", "interrupted", "error")


def _f(v: float | None, fmt: str = ".3f") -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, fmt)


def _reasons(d: dict[str, int], limit: int = 6) -> list[str]:
    items = sorted(d.items(), key=lambda kv: -kv[1])
    lines = [f"      {v:>8}  {k}" for k, v in items[:limit]]
    if len(items) > limit:
        lines.append(f"      {sum(v for _, v in items[limit:]):>8}  ({len(items) - limit} more reasons)")
    return lines


def format_file(r: FileReport) -> str:
    """The block of one file: status, counts with reasons, then the scores."""
    status = "FAILED: " + r.error if r.error else "ok"
    if r.interrupted:
        status = f"INTERRUPTED ({r.interrupted}): scored and written up to where it stopped" + (
            f"; {status}" if r.error else "")
    lines = [f"{r.path}  [{r.format or '?'}]  {status}"]
    if r.format == "live":
        lines.append(f"  duration {_f(r.duration_s, '.1f')} s (autopilot clock, summed over reboots)")
    else:
        lines.append(f"  duration {_f(r.duration_s, '.1f')} s (autopilot clock); {r.frames} frames/rows read, "
                     f"{r.not_decoded} frames not decoded (fast path)")
    lines.append(f"  samples used {r.samples_used}, skipped {r.samples_skipped}")
    lines += _reasons(r.skipped)
    if r.noted:
        lines.append("  noted (data still used):")
        lines += _reasons(r.noted)
    resets = sum(r.resets.values())
    by_kind = ", ".join(f"{k.removeprefix('reset: ')} {v}" for k, v in r.resets.items())
    lines.append(f"  gaps > gap_s {r.gaps} (longest {_f(r.longest_gap_s, '.2f')} s), resets {resets}"
                 + (f" ({by_kind})" if resets else "")
                 + f", positions rejected by the innovation gate {r.gated} (axis-samples)")
    lines.append(f"  {'velocity RMSE (m/s)':<28}{'vs log (autopilot EKF)':>24}{'vs truth':>12}")
    lines.append(f"  {'observer':<28}{_f(r.rmse_vs_log_mps):>24}{_f(r.rmse_vs_truth_mps):>12}")
    lines.append(f"  {'constant-velocity KF':<28}{_f(r.kf_cv_rmse_vs_log_mps):>24}{_f(r.kf_cv_rmse_vs_truth_mps):>12}")
    if r.paper_rmse_vs_log_mps is not None or r.paper_rmse_vs_truth_mps is not None:
        lines.append(f"  {'paper observer (literal)':<28}{_f(r.paper_rmse_vs_log_mps):>24}"
                     f"{_f(r.paper_rmse_vs_truth_mps):>12}  (expected to diverge: docs/paper-reproduction.md)")
    lines.append(f"  truth: {r.truth_source or 'none'}; weights converge at "
                 + (f"{r.converge_s:.1f} s" if r.converge_s is not None else "- (not within the log)"))
    lines += [f"  airframe change at {c}" for c in r.airframe_changes]
    if r.outputs:
        lines.append("  wrote " + ", ".join(r.outputs))
    return "\n".join(lines)


def format_table(reports: list[FileReport]) -> str:
    """Every file's block, then a one-line-per-file summary when there are several."""
    out = [format_file(r) for r in reports]
    if len(reports) > 1:
        out.append(f"{'file':<44}{'dur s':>8}{'used':>8}{'skip':>8}{'rst':>5}{'obs/log':>9}{'obs/tru':>9}"
                   f"{'kf/log':>9}{'conv s':>8}  status")
        for r in reports:
            name = r.path if len(r.path) <= 43 else "..." + r.path[-40:]
            state = "INTERRUPTED" if r.interrupted else ("FAILED" if r.error else "ok")
            out.append(f"{name:<44}{_f(r.duration_s, '.1f'):>8}{r.samples_used:>8}{r.samples_skipped:>8}"
                       f"{sum(r.resets.values()):>5}{_f(r.rmse_vs_log_mps):>9}{_f(r.rmse_vs_truth_mps):>9}"
                       f"{_f(r.kf_cv_rmse_vs_log_mps):>9}{_f(r.converge_s, '.1f'):>8}  {state}")
    return "\n\n".join(out)


def _num(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def json_report(reports: list[FileReport]) -> str:
    """``{"files": [...]}`` on one line (null where a figure does not apply)."""
    rows = []
    for r in reports:
        row = {"path": r.path, "duration_s": _num(r.duration_s), "samples_used": r.samples_used,
               "samples_skipped": r.samples_skipped, "resets": int(sum(r.resets.values())),
               "rmse_vs_log_mps": _num(r.rmse_vs_log_mps), "rmse_vs_truth_mps": _num(r.rmse_vs_truth_mps),
               "kf_cv_rmse_vs_log_mps": _num(r.kf_cv_rmse_vs_log_mps), "converge_s": _num(r.converge_s),
               "interrupted": r.interrupted, "error": r.error}
        rows.append({k: row[k] for k in JSON_KEYS})
    return json.dumps({"files": rows}, allow_nan=False)
