"""The plant's own logs: a tlog with its truth sidecar (``NAME.csv``/``NAME.parquet``) beside it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import LogError

SIDECAR_SUFFIXES = (".csv", ".parquet")


def find_sidecar(log_path: str | Path) -> Path | None:
    """``NAME.csv`` or ``NAME.parquet`` beside ``NAME.tlog``, if one exists."""
    p = Path(log_path)
    for suffix in SIDECAR_SUFFIXES:
        cand = p.with_suffix(suffix)
        if cand.is_file():
            return cand
    return None


def load_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t_s (K,), vel_ned (K, 3)) from a truth sidecar (sitl_plant.truthlog); LogError if unusable."""
    from sitl_plant.truthlog import read_truth

    p = Path(path)
    try:
        cols = read_truth(p)
    except (OSError, ValueError, StopIteration, KeyError) as exc:
        raise LogError(f"truth file {p.name}: unreadable ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # pyarrow raises its own error types
        raise LogError(f"truth file {p.name}: unreadable ({type(exc).__name__}: {exc})") from None
    missing = [c for c in ("time_boot_ms", "vel_n", "vel_e", "vel_d") if c not in cols]
    if missing:
        raise LogError(f"truth file {p.name}: missing columns {', '.join(missing)}")
    # t_s is the exact tick time; time_boot_ms (the MAVLink clock) is its rounding to 1 ms.
    t = np.asarray(cols["t_s"], dtype=float) if "t_s" in cols else np.asarray(cols["time_boot_ms"], dtype=float) * 1e-3
    vel = np.stack([np.asarray(cols[c], dtype=float) for c in ("vel_n", "vel_e", "vel_d")], axis=1)
    ok = np.isfinite(t) & np.isfinite(vel).all(axis=1)
    if not ok.any():
        raise LogError(f"truth file {p.name}: no rows")
    return t[ok], vel[ok]
