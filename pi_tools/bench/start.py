"""``scripts/bench start``: time from ``pi-observer run`` to its first estimate, on a fresh install.

A wheel is built from a copy of the checkout (as ``pip install .`` builds one: the kernels compiled
in the build, ``setup.py``), installed non-editable into fresh virtual environments (no pip, the
dependencies seen through a .pth on this .venv, as tests/test_install.py does), and each started
with the plant already flying figure8 over loopback UDP. Cases:

- ``shipped``: the kernels the wheel ships, found where they were installed (numba's in-tree cache);
- ``unit``: the sandboxed unit's way, NUMBA_CACHE_DIR an empty state directory (seeded from the
  shipped kernels) and READY=1 on a notify socket;
- ``compile``: the same install with the shipped kernels deleted (what every install did before:
  numba compiles them at the first start).

Each case: ``cold`` (the first start of that install) and ``warm`` (the next one). The figure is
wall time from spawning the daemon to the first row of its CSV (written within 0.9 s of the estimate:
csv_sink.py), and to READY=1 where asked.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 300.0  # a cold compile on a loaded 2-core machine takes about a minute


@dataclass
class Start:
    case: str
    run: str  # cold / warm
    first_estimate_s: float | None
    ready_s: float | None
    log: str  # the daemon's "compiled kernels ready" line, if it logged one


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build_wheel(work: Path, reuse_kernels: bool = False) -> tuple[Path, float]:
    """A wheel of the checkout (tracked and untracked-not-ignored files, not docs/ or tests/),
    built offline with this interpreter; (wheel, seconds). ``reuse_kernels``: the kernels this
    checkout compiled travel with the copy (the build loads those still valid: seconds, not a
    minute; tests/test_install.py), else the build compiles them all, as a fresh install's does."""
    from service.runtime import PACKAGES

    src = work / "src"
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True, timeout=60).stdout.decode().split("\0")
    copies = [f for f in files if f and not f.startswith(("docs/", "tests/")) and (ROOT / f).is_file()]
    if reuse_kernels:
        copies += [str(p.relative_to(ROOT)) for pkg in PACKAGES for p in (ROOT / pkg).rglob("__pycache__/*.nb[ic]")]
    for f in copies:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, src / f)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                        "-w", str(work / "dist"), str(src)], capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"the wheel did not build: {r.stderr[-2000:]}")
    (whl,) = (work / "dist").glob("pi_observer-*.whl")
    return whl, time.perf_counter() - t0


def make_venv(root: Path, wheel: Path) -> Path:
    """A fresh venv with ``wheel`` installed (not editable), dependencies through a .pth."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=120)
    ask = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    purelib = Path(subprocess.run([str(root / "bin" / "python"), "-c", ask], capture_output=True, text=True,
                                  check=True).stdout.strip())
    (purelib / "_deps_from_dev_venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(root / "bin" / "python"), "install", "-q",
                    "--no-deps", "--no-index", str(wheel)], check=True, capture_output=True, timeout=600)
    return purelib


def strip_kernels(purelib: Path) -> int:
    """Delete the kernels an installed wheel shipped (numba's *.nbi / *.nbc); how many files."""
    from service.runtime import PACKAGES

    files = [p for pkg in PACKAGES for ext in ("nbi", "nbc") for p in (purelib / pkg).rglob(f"__pycache__/*.{ext}")]
    for p in files:
        p.unlink()
    return len(files)


def time_start(venv: Path, work: Path, env_extra: dict[str, str],
               notify: bool) -> tuple[float | None, float | None, str]:
    """Start the plant, then ``pi-observer run`` into a CSV; seconds from the daemon's spawn to the
    first CSV row (and to READY=1 with ``notify``), and its kernel log line."""
    port = _free_udp_port()
    work.mkdir(parents=True, exist_ok=True)
    csv = work / "est.csv"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "NUMBA_CACHE_DIR")}
    env.update(env_extra)
    ready: list[float] = []
    sock = None
    stop = threading.Event()
    if notify:
        path = str(work / "notify.sock")
        if os.path.exists(path):
            os.unlink(path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(0.05)
        env["NOTIFY_SOCKET"] = path
    plant = subprocess.Popen([str(Path(sys.executable).with_name("sitl-plant")), "--scenario", "figure8", "--out",
                              f"udpout:127.0.0.1:{port}", "--duration", "inf", "-q"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    proc = subprocess.Popen([str(venv / "bin" / "pi-observer"), "run", "--connect", f"udpin://127.0.0.1:{port}",
                             "--csv", str(csv), "--log-format", "kv"], cwd=work, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def read_notify() -> None:
        while sock is not None and not stop.is_set():
            try:
                if "READY=1" in sock.recv(4096).decode():
                    ready.append(time.monotonic() - t0)
            except (TimeoutError, BlockingIOError):
                pass

    reader = threading.Thread(target=read_notify, daemon=True)
    reader.start()
    first = None
    try:
        while time.monotonic() - t0 < TIMEOUT_S and proc.poll() is None:
            try:
                with open(csv, "rb") as f:
                    if f.read().count(b"\n") >= 2:  # the header and one row
                        first = time.monotonic() - t0
                        break
            except FileNotFoundError:
                pass
            time.sleep(0.02)
    finally:
        for p in (proc, plant):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=60)[1] or ""
        plant.wait(timeout=30)
        stop.set()
        reader.join(timeout=2)
        if sock is not None:
            sock.close()
    line = next((x.strip() for x in err.splitlines() if "compiled kernels ready" in x), "")
    return first, (ready[0] if ready else None), line


def run_start(runs: int = 1, keep: str | None = None) -> list[Start]:
    """Every case, cold then warm (``runs`` warm starts); prints as it goes."""
    base = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="pi-observer-start-"))
    base.mkdir(parents=True, exist_ok=True)
    print(f"building the wheel (kernels compiled in the build) in {base} ...", file=sys.stderr)
    wheel, build_s = build_wheel(base / "build")
    print(f"wheel {wheel.name}: {wheel.stat().st_size / 1e6:.1f} MB, built in {build_s:.0f} s", file=sys.stderr)
    out: list[Start] = []
    for case in ("shipped", "unit", "compile"):
        venv = base / f"venv-{case}"
        purelib = make_venv(venv, wheel)
        if case == "compile":
            print(f"  {case}: {strip_kernels(purelib)} shipped kernel files deleted", file=sys.stderr)
        extra = {"STATE_DIRECTORY": str(base / f"state-{case}"),
                 "NUMBA_CACHE_DIR": str(base / f"state-{case}" / "numba-cache")} if case == "unit" else {}
        for i in range(1 + runs):
            run = "cold" if i == 0 else "warm"
            first, ready, line = time_start(venv, base / f"run-{case}-{i}", extra, notify=case == "unit")
            out.append(Start(case, run, first, ready, line))
            print(f"  {case:8s} {run}: first estimate {_s(first)}, READY {_s(ready)}  {line}", file=sys.stderr)
    if not keep:
        shutil.rmtree(base, ignore_errors=True)
    return out


def _s(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} s"


def format_table(rows: list[Start]) -> str:
    lines = ["| install | start | first estimate | READY=1 | kernels (daemon's log) |", "|---|---|---|---|---|"]
    for r in rows:
        kern = " ".join(w for w in r.log.split() if w.startswith(("seconds=", "from_cache=", "compiled_now=")))
        lines.append(f"| {r.case} | {r.run} | {_s(r.first_estimate_s)} | {_s(r.ready_s)} | {kern or '-'} |")
    return "\n".join(lines)


def cmd_start(args) -> int:
    rows = run_start(runs=args.runs, keep=args.keep)
    print(format_table(rows))
    if args.json:
        print(json.dumps([r.__dict__ for r in rows]))
    return 0 if all(r.first_estimate_s is not None for r in rows) else 1
