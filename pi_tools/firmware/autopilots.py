"""Start and stop the real firmware: PX4 v1.15.4 SITL with SIH, ArduCopter 4.5.7 SITL (../shared/firmware).

Each runs headless in a fresh folder of the session's working folder, with its parameters given at
boot (PX4: ``param set`` lines appended to a private copy of its airframe file; ArduCopter: one more
defaults file), a speed factor, and the ports a ground station and a companion computer use. Runs
only inside the session's namespace (``sandbox``): the ports are the firmware's standard ones.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from .sandbox import FIRMWARE, stop

PX4_AIRFRAME = "init.d-posix/airframes/10040_sihsim_quadx"
ARDUPILOT_HOME = "-35.363261,149.165230,584,353"  # ArduPilot's SITL home (CMAC), its README's
FRAMES = ("+", "x", "hexa", "octa")  # ArduCopter frames flown (--model), quad '+' the default
_FRAME_PARAMS = {"+": {"FRAME_CLASS": 1, "FRAME_TYPE": 0}, "x": {"FRAME_CLASS": 1, "FRAME_TYPE": 1},
                 "hexa": {"FRAME_CLASS": 2, "FRAME_TYPE": 0}, "octa": {"FRAME_CLASS": 3, "FRAME_TYPE": 0}}


@dataclass(frozen=True)
class Ports:
    """Where the ground station and the companion computer (the daemon) connect, in the namespace."""

    gcs: str
    companion: str  # pymavlink connection string
    companion_mavsdk: str  # the same, in MAVSDK's grammar


PX4_PORTS = Ports("udpin:127.0.0.1:14550", "udpin:127.0.0.1:14540", "udpin://127.0.0.1:14540")
ARDUPILOT_PORTS = Ports("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5762", "tcpout://127.0.0.1:5762")


@dataclass
class Firmware:
    """One firmware process in ``folder``; ``start`` (again after ``stop``: a reboot of the same
    vehicle, its parameters kept), ``stop`` by pid."""

    kind: str  # "px4" | "ardupilot"
    folder: Path
    speedup: float = 1.0
    frame: str = "+"
    params: dict[str, float] = field(default_factory=dict)
    proc: subprocess.Popen | None = None
    starts: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("px4", "ardupilot"):
            raise ValueError(f"firmware: px4 or ardupilot, got {self.kind!r}")
        if self.kind == "ardupilot" and self.frame not in FRAMES:
            raise ValueError(f"frame: one of {FRAMES}, got {self.frame!r}")
        if self.kind == "px4" and self.frame != "+":
            raise ValueError("frame: PX4 SIH flies its quadrotor x (sihsim_quadx) only")
        self.folder = Path(self.folder)

    @property
    def ports(self) -> Ports:
        return PX4_PORTS if self.kind == "px4" else ARDUPILOT_PORTS

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> None:
        """Boot the firmware (the first start prepares a fresh folder)."""
        if self.alive():
            raise RuntimeError(f"{self.kind} already running (pid {self.pid})")
        if self.starts == 0:
            if self.folder.exists():
                shutil.rmtree(self.folder)
            self.folder.mkdir(parents=True)
        cmd, env = self._px4() if self.kind == "px4" else self._ardupilot()
        out = open(self.folder / f"console-{self.starts}.txt", "wb")  # noqa: SIM115 - the child holds it
        try:
            self.proc = subprocess.Popen(cmd, cwd=self.folder, env=env, stdin=subprocess.DEVNULL, stdout=out,
                                         stderr=subprocess.STDOUT)
        finally:
            out.close()
        self.starts += 1

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 2 s; reaped."""
        if self.proc is not None:
            stop(self.proc)

    def logs(self) -> list[Path]:
        """The firmware's own logs of every boot: PX4's .ulg, ArduPilot's DataFlash .BIN, in order."""
        pattern = "run/log/*/*.ulg" if self.kind == "px4" else "logs/*.BIN"
        return sorted(self.folder.glob(pattern), key=lambda p: (p.stat().st_mtime, p.name))

    # --- command lines -------------------------------------------------------------------------
    def _px4(self) -> tuple[list[str], dict[str, str]]:
        root = FIRMWARE / "px4"
        etc, bindir = self.folder / "etc", self.folder / "bin"
        if not etc.exists():  # a private ROMFS with this vehicle's parameters; px4-* command links
            shutil.copytree(root / "etc", etc, copy_function=shutil.copyfile)
            with open(etc / PX4_AIRFRAME, "a") as f:
                f.write("\n# pi-observer firmware harness: this vehicle's parameters\n")
                f.writelines(f"param set {k} {_num(v)}\n" for k, v in self.params.items())
            bindir.mkdir()
            (self.folder / "run").mkdir()
            for p in (root / "bin").iterdir():
                if p.name.startswith("px4"):
                    (bindir / p.name).symlink_to(p if p.name == "px4-alias.sh" else root / "bin" / "px4")
        env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim",
                   PX4_SIM_SPEED_FACTOR=_num(self.speedup), PATH=f"{bindir}:{os.environ.get('PATH', '')}")
        return [str(bindir / "px4"), "-d", "-w", str(self.folder / "run"), str(etc)], env

    def _ardupilot(self) -> tuple[list[str], dict[str, str]]:
        root = FIRMWARE / "ardupilot"
        parm = self.folder / "vehicle.parm"
        if not parm.exists():
            params = {**_FRAME_PARAMS[self.frame], **self.params}
            parm.write_text("".join(f"{k}\t{_num(v)}\n" for k, v in params.items()))
        defaults = [root / "params" / "copter.parm"]
        if (root / "params" / f"copter-{self.frame}.parm").is_file():
            defaults.append(root / "params" / f"copter-{self.frame}.parm")
        defaults.append(parm)
        cmd = [str(root / "arducopter"), "--model", self.frame, "--speedup", _num(self.speedup), "-I0",
               "--home", ARDUPILOT_HOME, "--defaults", ",".join(str(p) for p in defaults)]
        return cmd, dict(os.environ)


def _num(v: float) -> str:
    return format(float(v), "g") if float(v) != int(v) else str(int(v))
