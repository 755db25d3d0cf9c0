"""Screenshot of the Rerun web viewer with the default blueprint (docs/images/rerun-demo.png).

Flies the software plant into a RerunSink in serve mode (plant -> UDP loopback -> decoder ->
estimator -> sink), then opens the served web viewer in headless Chromium (Playwright driving
Debian's /usr/bin/chromium with a software GL) and saves a PNG. Run it via scripts/screenshot.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

from ..decode import MavlinkDecoder
from ..estimator import Estimator
from ..samples import GroundTruth
from .rerun_sink import RerunSink

CHROMIUM_ARGS = ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader",
                 "--use-angle=swiftshader", "--ignore-gpu-blocklist"]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port free on 127.0.0.1 now (TCP or UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def feed_from_plant(sink, scenario: str = "figure8", duration_s: float = 40.0, speed: float = 4.0,
                    paper: bool = True, idle_s: float = 3.0) -> Estimator:
    """Run ``sitl-plant`` into a loopback UDP port and feed every estimate and truth to ``sink``."""
    from pymavlink import mavutil

    port = free_port(socket.SOCK_DGRAM)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    plant = subprocess.Popen([sys.executable, "-m", "sitl_plant.cli", "--scenario", scenario, "--out",
                              f"udpout:127.0.0.1:{port}", "--speed", str(speed), "--duration", str(duration_s),
                              "--seed", "1", "-q"], stdin=subprocess.DEVNULL)
    decoder, estimator = MavlinkDecoder(), Estimator(paper=paper)
    sink.event(f"plant: scenario {scenario}, {duration_s:g} s at speed {speed:g}")
    last_rx = time.monotonic()
    try:
        while True:
            msg = conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                if plant.poll() is not None and time.monotonic() - last_rx > 0.5 or time.monotonic() - last_rx > idle_s:
                    break
                continue
            last_rx = time.monotonic()
            sample = decoder.decode(msg)
            if sample is None:
                continue
            if isinstance(sample, GroundTruth):
                sink.truth(sample)
            est = estimator.push(sample)
            if est is not None:
                sink.estimate(est, time.time())
    finally:
        if plant.poll() is None:
            plant.terminate()
        plant.wait(timeout=10)
        conn.close()
    sink.event(f"plant finished: {estimator.counts['estimates']} estimates")
    return estimator


def capture(url: str, png: Path, wait_s: float = 20.0, width: int = 1800, height: int = 1100,
            chromium: str = "/usr/bin/chromium") -> None:
    """Open ``url`` in headless Chromium, wait for the viewer to draw, save a PNG."""
    from playwright.sync_api import sync_playwright

    png.parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, wait_until="load", timeout=60_000)
            page.wait_for_timeout(wait_s * 1000)
            page.screenshot(path=str(png))
        finally:
            browser.close()


def main(argv: list[str] | None = None) -> int:
    """Fly the plant into a served recording, screenshot the web viewer."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images/rerun-demo.png"))
    ap.add_argument("--rrd", type=Path, default=None, help="also save the recording here")
    ap.add_argument("--scenario", default="figure8")
    ap.add_argument("--duration", type=float, default=40.0, help="simulated seconds")
    ap.add_argument("--speed", type=float, default=2.0, help="sim seconds per wall second")
    ap.add_argument("--flush-tick", type=float, default=1.0,
                    help="Rerun batcher flush tick in s (bigger chunks load faster in a software-rendered viewer)")
    ap.add_argument("--wait", type=float, default=35.0, help="seconds for the viewer to load and draw")
    ap.add_argument("--size", default="1800x1100", help="viewport WIDTHxHEIGHT")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    sink = RerunSink(f"serve:127.0.0.1:{free_port()}", web_port=free_port(), paper=True,
                     save_path=str(a.rrd) if a.rrd else None, flush_tick_s=a.flush_tick)
    try:
        if sink.web_url is None:
            print(f"no web viewer: {dict(sink.errors)}", file=sys.stderr)
            return 1
        est = feed_from_plant(sink, a.scenario, a.duration, a.speed)
        print(f"{est.counts['estimates']} estimates; viewer at {sink.web_url}", file=sys.stderr)
        sink.flush()
        capture(sink.web_url, a.out, a.wait, w, h, a.chromium)
    finally:
        sink.close()
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
