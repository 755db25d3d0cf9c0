"""Installs like a package (issue 12): a wheel built from the checkout bundles the default
configuration and every plant scenario; installed non-editable into a fresh virtual environment
(offline: no index, the dependencies seen through a .pth on this .venv's site-packages), `replay`,
`run` and `sitl-plant` work from outside the checkout; and the systemd unit's start works in its
own environment: a read-only installed tree, no writable home, numba's cache in the unit's state
directory, READY sent, the daemon serving (systemd itself does not run here)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import threading
import time
import zipfile
from pathlib import Path

import pytest

from pi_tools.bench.start import build_wheel, make_venv

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "config" / "pi-observer.service"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """pi-observer's wheel, built offline from a copy of the checkout (the checkout stays clean),
    with the kernels this checkout compiled (the build reuses those still valid)."""
    if subprocess.run(["git", "rev-parse"], cwd=ROOT, capture_output=True, timeout=60).returncode != 0:
        pytest.skip("not a git checkout: cannot list the files a wheel is built from")
    try:
        return build_wheel(tmp_path_factory.mktemp("build"), reuse_kernels=True)[0]
    except RuntimeError as exc:
        pytest.fail(str(exc))


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh venv with the wheel installed (not editable); dependencies from this .venv via a .pth."""
    root = tmp_path_factory.mktemp("install") / "venv"
    make_venv(root, wheel)
    return root


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Plant:
    """The software plant in a thread of this process, sending to a loopback port."""

    def __init__(self, port: int):
        from sitl_plant.cli import PlantOptions, PlantRunner

        self.runner = PlantRunner(PlantOptions(scenario="figure8", out=f"udpout:127.0.0.1:{port}", speed=1.0,
                                               duration_s=120.0, seed=1))
        self.runner.open()
        self.thread = self.runner.start()

    def stop(self) -> None:
        self.runner.stop()
        self.thread.join(timeout=10)


def _site(venv: Path) -> Path:
    return Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import service, pathlib; "
                                "print(pathlib.Path(service.__file__).parent.parent)"],
                               capture_output=True, text=True, check=True, cwd="/").stdout.strip())


def test_the_wheel_bundles_every_config_file_and_scenario(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    expect = {f"service/_defaults/{p.name}": p for p in sorted((ROOT / "config").glob("*.toml"))}
    expect["service/_defaults/pi-observer.service"] = UNIT
    expect |= {f"sitl_plant/_scenarios/{p.name}": p for p in sorted((ROOT / "config" / "scenarios").glob("*.toml"))}
    assert len(expect) >= 9
    with zipfile.ZipFile(wheel) as z:
        for name, src in expect.items():
            assert name in names, name
            assert z.read(name) == src.read_bytes(), f"{name} differs from {src}"  # the same bytes as config/


def test_the_wheel_ships_every_package_typed(wheel):
    """service, sitl_plant and the shared pi_common, each with its py.typed marker (PEP 561)."""
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in ("service", "sitl_plant", "pi_common"):
        assert f"{pkg}/py.typed" in names, pkg
        assert (ROOT / pkg / "py.typed").is_file(), pkg
        sources = {str(p.relative_to(ROOT)) for p in (ROOT / pkg).rglob("*.py") if "_defaults" not in p.parts}
        assert sources <= names, sorted(sources - names)[:5]


def test_the_wheel_ships_the_kernels_compiled_in_its_build(wheel):
    """setup.py compiles every kernel module's functions in the build (numba's cache files), for
    the live path and a replay: an install on this machine loads them instead of compiling."""
    names = [n for n in zipfile.ZipFile(wheel).namelist() if n.endswith((".nbi", ".nbc"))]
    for prefix in ("service/observer/__pycache__/_flight_kernel.run_kernel-", "service/observer/__pycache__/"
                   "_flight_kernel.step_kernel-", "service/__pycache__/decode._decode-",
                   "service/__pycache__/reset_policy.admit-", "service/__pycache__/scoring._match-"):
        got = [n for n in names if n.startswith(prefix)]
        assert any(n.endswith(".nbi") for n in got) and any(n.endswith(".nbc") for n in got), prefix


def test_installed_package_replays_and_runs_from_outside_the_checkout(venv, tmp_path):
    site = _site(venv)
    assert ROOT not in site.parents and site != ROOT, site  # the installed copy, not this checkout
    bin_ = venv / "bin"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba")
    work = tmp_path / "elsewhere"
    work.mkdir()
    r = subprocess.run([str(bin_ / "sitl-plant"), "--list-scenarios"], cwd=work, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "figure8" in r.stdout and "hover_gusts" in r.stdout, r.stderr
    r = subprocess.run([str(bin_ / "sitl-plant"), "--scenario", "figure8", "--fast", "--duration", "20", "--out",
                        "udpout:127.0.0.1:9", "--tlog", "fig8.tlog", "--truth", "fig8.csv", "-q"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run([str(bin_ / "pi-observer"), "replay", "fig8.tlog", "--csv", "est.csv"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "fig8.tlog  [tlog]  ok" in r.stdout and "truth: sidecar fig8.csv" in r.stdout
    assert (work / "est.csv").stat().st_size > 10_000
    port = _free_udp_port()
    r = subprocess.run([str(bin_ / "pi-observer"), "run", "--connect", f"udpin://127.0.0.1:{port}", "--duration", "2"],
                       cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "velocity RMSE (m/s)" in r.stdout and "no such configuration file" not in r.stderr


# --- the systemd unit ---------------------------------------------------------------------------
def unit_service_section(path: Path = UNIT) -> dict[str, list[str]]:
    """[Service] of a unit file: key -> every value given (systemd allows repeats)."""
    out: dict[str, list[str]] = {}
    section = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        if section == "Service" and "=" in line:
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_file_keeps_numba_in_its_state_directory_and_waits_long_enough():
    svc = unit_service_section()
    env = dict(e.split("=", 1) for v in svc["Environment"] for e in shlex.split(v))
    state = f"/var/lib/{svc['StateDirectory'][0]}"
    assert env["NUMBA_CACHE_DIR"].startswith(state + "/")  # writable under ProtectSystem=strict
    assert svc["ProtectSystem"] == ["strict"] and svc["ProtectHome"] == ["yes"]
    timeout = svc["TimeoutStartSec"][0]
    assert int(timeout) >= 600  # a first compile on a Raspberry Pi 4 (docs/SERVICE.md) with margin
    assert svc["Type"] == ["notify"]


def test_unit_exposure_score_as_documented():
    """`systemd-analyze security` of the unit: the figure written in docs/SERVICE.md."""
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed here")
    r = subprocess.run([exe, "security", "--offline=yes", str(UNIT)], capture_output=True, text=True, timeout=120)
    line = [x for x in (r.stdout + r.stderr).splitlines() if "Overall exposure level" in x]
    if r.returncode not in (0, 1) or not line:
        pytest.skip(f"systemd-analyze security --offline is not usable here: {r.stderr[-300:]}")
    score = float(line[0].split(":")[-1].split()[0])
    doc = (ROOT / "docs" / "SERVICE.md").read_text()
    assert f"**{score:.1f}**" in doc, (score, "docs/SERVICE.md")
    assert score <= 2.0


def _sandbox_prefix(read_only: list[Path]) -> list[str]:
    """A command prefix making ``read_only`` read-only for the child, as ProtectSystem=strict does."""
    if os.geteuid() != 0:
        return []  # not root: plain permissions are enough (set by the caller)
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("running as root without unshare: cannot make a read-only tree")
    probe = subprocess.run([unshare, "--mount", "--propagation", "private", "true"], capture_output=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"running as root and mount namespaces are not allowed: {probe.stderr[-200:]!r}")
    mounts = " && ".join(f"mount --bind {shlex.quote(str(p))} {shlex.quote(str(p))} && "
                         f"mount -o remount,bind,ro {shlex.quote(str(p))}" for p in read_only)
    return [unshare, "--mount", "--propagation", "private", "sh", "-c", f'{mounts} && exec "$@"', "sh"]


def test_unit_starts_in_its_own_sandbox_and_serves(venv, tmp_path):
    """The unit's ExecStart, Environment and StateDirectory, with the installed tree and the home
    read-only (and this checkout too): READY=1 comes, estimates flow, SIGTERM exits 0, and numba's
    compiled kernels are in the state directory."""
    svc = unit_service_section()
    site = _site(venv)
    state = tmp_path / "var-lib-pi-observer"
    home = tmp_path / "home"
    for d in (state, home):
        d.mkdir()
    unit_state = f"/var/lib/{svc['StateDirectory'][0]}"
    env = {"PATH": "/usr/bin:/bin", "HOME": str(home), "LANG": "C.UTF-8", "STATE_DIRECTORY": str(state)}
    for v in svc.get("Environment", []):
        for e in shlex.split(v):
            k, _, val = e.partition("=")
            env[k] = val.replace(unit_state, str(state))
    notify_path = str(tmp_path / "notify.sock")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(0.2)
    env["NOTIFY_SOCKET"] = notify_path
    port = _free_udp_port()
    exec_start = shlex.split(svc["ExecStart"][0])
    assert exec_start[0].endswith("/bin/pi-observer") and exec_start[1] == "run"
    argv = [str(venv / "bin" / "pi-observer"), *exec_start[1:]]
    cfg = tmp_path / "etc-pi-observer" / "service.toml"
    cfg.parent.mkdir()
    cfg.write_text(f'[source]\nconnect = "udpin://127.0.0.1:{port}"\n[sinks]\ncsv = "estimates.csv"\n')
    argv[argv.index("--config") + 1] = str(cfg)
    shipped = {p: p.stat().st_mtime_ns for p in site.rglob("*.nb[ic]")}  # the kernels the wheel ships
    assert shipped, "the installed wheel ships no compiled kernels"
    read_only = [site, home, ROOT]
    if os.geteuid() != 0:
        for p in (site, home):
            subprocess.run(["chmod", "-R", "a-w", str(p)], check=True)
    proc = subprocess.Popen(_sandbox_prefix(read_only) + argv, cwd=state, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    messages: list[str] = []
    stop = threading.Event()

    def read() -> None:
        while not stop.is_set():
            try:
                messages.append(notify.recv(4096).decode())
            except (TimeoutError, BlockingIOError):
                pass

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    plant = None
    try:
        t0 = time.monotonic()
        while not any("READY=1" in m for m in messages):  # the shipped kernels: seconds (a compile: ~40 s)
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() - t0 < 280, "no READY within the unit's TimeoutStartSec"
            time.sleep(0.2)
        ready_s = time.monotonic() - t0
        plant = _Plant(port)
        csv = state / "estimates.csv"
        t1 = time.monotonic()
        while not (csv.exists() and csv.stat().st_size > 3000):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() - t1 < 60, "no estimates written"
            time.sleep(0.2)
        assert any("STATUS=estimating" in m for m in messages), messages
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        if plant is not None:
            plant.stop()
        stop.set()
        reader.join(timeout=2)
        notify.close()
        if os.geteuid() != 0:
            subprocess.run(["chmod", "-R", "u+w", str(site), str(home)], check=False)
    print(f"READY after {ready_s:.1f} s (cold start in the sandbox, the shipped kernels)")
    assert proc.returncode == 0, err[-3000:]
    assert any("STOPPING=1" in m for m in messages)
    assert "velocity RMSE (m/s)" in out
    cache = list((state / "numba-cache").rglob("*.nbi"))
    assert cache, "numba's index files are not in the state directory"
    # nothing written in the tree or home; the kernels came from the wheel (seeded), none compiled
    assert {p: p.stat().st_mtime_ns for p in site.rglob("*.nb[ic]")} == shipped and not (home / ".cache").exists()
    compiled = [int(n) for n in re.findall(r"compiled_now=(\d+)", err)]
    assert compiled in ([], [0]), (compiled, [x for x in err.splitlines() if "kernels" in x])
