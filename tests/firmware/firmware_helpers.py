"""Shared helpers of the firmware tests (imported by them). The real firmware (PX4 SIH, ArduCopter
SITL from ../shared/firmware) absent, or not root: the tests skip with the reason; CI
(PI_OBSERVER_REQUIRE_SHARED=1: it always has both and runs as root) turns that into a failure.
A module flies each of its flights once (``flown``, from a module-scoped fixture) and every test
of the module asserts on it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import psutil
import pytest

from pi_tools.firmware import sandbox
from pi_tools.firmware.session import SessionResult, SessionSpec, fly


def require_firmware() -> None:
    why = sandbox.unavailable()
    if why is None:
        return
    if os.environ.get("PI_OBSERVER_REQUIRE_SHARED") == "1":
        pytest.fail(f"{why}; PI_OBSERVER_REQUIRE_SHARED=1 (CI) requires the firmware tests to run")
    pytest.skip(why)


def firmware_processes() -> list[psutil.Process]:
    """Every process running a binary of ../shared/firmware."""
    root = str(sandbox.FIRMWARE.resolve())
    out = []
    for p in psutil.process_iter(["exe", "cmdline"]):
        try:
            exe = p.info["exe"] or ""
            cmd = " ".join(p.info["cmdline"] or [])
        except (psutil.Error, TypeError):
            continue
        if exe.startswith(root) or cmd.startswith(root):
            out.append(p)
    return out


class Flown:
    """A finished session and its files."""

    def __init__(self, spec: SessionSpec, folder: Path, result: SessionResult):
        self.spec, self.folder, self.result = spec, folder, result

    def log_records(self) -> list[dict]:
        """The daemon's JSON log lines."""
        out = []
        for line in (self.folder / "daemon.log").read_text().splitlines():
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
        return out

    def messages(self) -> list[str]:
        return [r.get("msg", "") for r in self.log_records()]

    def record(self, msg: str) -> dict:
        return next(r for r in self.log_records() if r.get("msg") == msg)

    def why(self) -> str:
        tails = []
        for name in ("gcs.log", "daemon.log", "session.log"):
            p = self.folder / name
            if p.is_file():
                tails.append(f"--- {name}:\n" + "\n".join(p.read_text().splitlines()[-15:]))
        return f"{self.result.error}\n" + "\n".join(tails)


def flown(spec: SessionSpec, tmp_path_factory, name: str) -> Flown:
    require_firmware()
    folder = tmp_path_factory.mktemp(name)
    res = fly(spec, folder)
    f = Flown(spec, folder, res)
    assert res.ok, f.why()
    assert not firmware_processes(), "a firmware process outlived its session"
    return f
