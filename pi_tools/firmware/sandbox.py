"""A private namespace for one firmware session: its own network (loopback only), mounts (a private
/tmp) and process ids.

Both firmwares open sockets (ArduPilot's TCP servers bind every interface) and PX4 hard-codes its
``/tmp/px4-sock-N`` and ``/tmp/px4_lock-N`` files, so a session runs under ``unshare --net --mount
--pid --fork --kill-child``: nothing it opens is reachable from outside, two sessions never share a
port or a lock file, and when the session's first process (this module's ``_init``) ends, for any
reason, the kernel kills every process left in the namespace; ``--kill-child`` kills ``_init`` when
``unshare`` itself dies. Needs root; ``unavailable()`` says why not otherwise.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FIRMWARE = Path(os.environ.get("PI_OBSERVER_FIRMWARE") or REPO.parent / "shared" / "firmware")
PRIVATE_TMP = Path("/tmp")


def unavailable() -> str | None:
    """Why firmware cannot run here (None: it can): root, the tools and the firmware itself."""
    if not (FIRMWARE / "px4" / "bin" / "px4").is_file() or not (FIRMWARE / "ardupilot" / "arducopter").is_file():
        return f"{FIRMWARE}: no firmware (the PX4 and ArduCopter SITL builds beside the checkout, ../shared/firmware)"
    if os.geteuid() != 0:
        return "not root: the firmware runs only inside a private network namespace (unshare -n), which needs root"
    for tool in ("unshare", "ip", "mount"):
        if shutil.which(tool) is None:
            return f"no {tool} on PATH (util-linux / iproute2): the firmware runs only inside a private namespace"
    return None


@dataclass
class Finished:
    """How a sandboxed command ended."""

    returncode: int | None  # None: killed at the time limit
    seconds: float
    timed_out: bool


def run(argv: list[str], workdir: Path, timeout_s: float, log_path: Path | None = None,
        env: dict[str, str] | None = None) -> Finished:
    """Run ``argv`` inside a fresh namespace with ``workdir`` (and the code, the interpreter and the
    firmware) visible at their own paths; at ``timeout_s`` everything in it is killed."""
    why = unavailable()
    if why:
        raise RuntimeError(why)
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    keep = [workdir, REPO, Path(sys.prefix), Path(sys.base_prefix), FIRMWARE.resolve()]
    cmd = ["unshare", "--net", "--mount", "--pid", "--fork", "--kill-child", "--mount-proc",
           sys.executable, "-m", "pi_tools.firmware.sandbox", *[f"--keep={p}" for p in keep], "--", *argv]
    t0 = time.monotonic()
    out = open(log_path, "ab") if log_path else subprocess.DEVNULL  # noqa: SIM115 - closed below
    try:
        proc = subprocess.Popen(cmd, cwd=workdir, stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        try:
            rc: int | None = proc.wait(timeout=timeout_s)
            timed_out = False
        except subprocess.TimeoutExpired:
            rc, timed_out = None, True
        finally:
            stop(proc)
    finally:
        if log_path:
            out.close()  # type: ignore[union-attr]
    return Finished(rc, time.monotonic() - t0, timed_out)


def stop(proc: subprocess.Popen, grace_s: float = 2.0) -> None:
    """End a process by its pid: SIGTERM, then SIGKILL after ``grace_s`` (ArduCopter SITL has been
    seen to outlive SIGTERM for an hour); reaped either way."""
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10.0)
    except ProcessLookupError:
        pass


# --- inside the namespace -------------------------------------------------------------------------
def _private_tmp(keep: list[Path]) -> None:
    """A private tmpfs on /tmp; every kept path under /tmp bound back at its own path (the mount
    hides them: each is held open first and re-bound from its file descriptor)."""
    under = [p for p in keep if p == PRIVATE_TMP or PRIVATE_TMP in p.parents]
    fds = [os.open(p, os.O_PATH | os.O_DIRECTORY) for p in under]
    subprocess.run(["mount", "-t", "tmpfs", "-o", "mode=1777", "tmpfs", str(PRIVATE_TMP)], check=True)
    for p, fd in zip(under, fds):
        p.mkdir(parents=True, exist_ok=True)
        subprocess.run(["mount", "--no-canonicalize", "--bind", f"/proc/self/fd/{fd}", str(p)], check=True,
                       pass_fds=(fd,))
        os.close(fd)


def _init(argv: list[str]) -> int:
    """PID 1 of the namespace: loopback up, the private /tmp, then the command as a child whose
    SIGTERM/SIGINT this forwards (PID 1 ignores signals it has no handler for)."""
    keep = [Path(a.split("=", 1)[1]) for a in argv if a.startswith("--keep=")]
    cmd = argv[argv.index("--") + 1:]
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    _private_tmp(keep)
    child = subprocess.Popen(cmd)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, _f: child.send_signal(s))
    return child.wait()


if __name__ == "__main__":
    sys.exit(_init(sys.argv[1:]))
