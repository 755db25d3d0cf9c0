"""Process set-up shared by the entry points: where numba keeps its compiled kernels.

numba caches the observer's compiled kernels (``cache=True``) beside the source, else in
``~/.cache/numba``; in a sandbox with neither writable (a systemd unit with ProtectSystem=strict,
ProtectHome=yes: the installed package is read-only, there is no home) it refuses to import
(``RuntimeError: cannot cache function ...: no locator available``). ``ensure_numba_cache``
then points NUMBA_CACHE_DIR at the unit's state directory ($STATE_DIRECTORY, set by systemd's
StateDirectory=), its cache directory, or a private temporary folder, in that order. Call it
before anything imports numba.

A wheel built from the checkout ships the kernels compiled when it was built (``setup.py`` runs
``build_kernels`` in its build folder: the packages' ``__pycache__/*.nbi|*.nbc``). numba keys its
cache by the source file's content (sha256), the compiled code's signature and the machine's CPU,
so an install on the machine that built it loads them instead of compiling: the daemon serves in
seconds, not a minute (the build needs the runtime dependencies: ``pip install
--no-build-isolation .``; an isolated build cannot compile, says so, and ships none). Where
numba caches elsewhere (NUMBA_CACHE_DIR: the sandboxed unit), ``seed_numba_cache`` copies them
there first. Another CPU, or another numba, simply compiles, as before.
"""

from __future__ import annotations

import os
import pickle
import shutil
import tempfile
from collections.abc import MutableMapping
from pathlib import Path

CHOSEN: str | None = None  # where ensure_numba_cache pointed numba, if it had to


def _writable_dir(path: Path) -> bool:
    """``path`` exists or can be made, and a file can be created in it (root included: a
    read-only mount fails here too)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
        return True
    except OSError:
        return False


def _numba_would_cache() -> bool:
    """numba's own locators would work: the kernels' __pycache__, or the user-wide cache dir."""
    kernels = Path(__file__).resolve().parent / "observer" / "__pycache__"
    if _writable_dir(kernels):
        return True
    user = Path(os.environ.get("XDG_CACHE_HOME") or Path(os.path.expanduser("~")) / ".cache") / "numba"
    return os.path.expanduser("~") != "~" and _writable_dir(user)


def ensure_numba_cache(env: MutableMapping[str, str] | None = None) -> str | None:
    """Set NUMBA_CACHE_DIR when numba could not cache by itself; returns the folder chosen (or None)."""
    global CHOSEN
    env = os.environ if env is None else env
    if env.get("NUMBA_CACHE_DIR") or _numba_would_cache():
        return None
    candidates = [Path(d) / "numba-cache" for var in ("STATE_DIRECTORY", "CACHE_DIRECTORY")
                  for d in (env.get(var) or "").split(":") if d]
    candidates.append(Path(tempfile.gettempdir()) / f"pi-observer-numba-{os.getuid()}")
    for c in candidates:
        if _writable_dir(c):
            env["NUMBA_CACHE_DIR"] = CHOSEN = str(c)
            return CHOSEN
    return None


PACKAGES = ("service", "pi_common", "sitl_plant")  # the installed packages that hold kernels


def shipped_kernel_dirs(root: Path | None = None) -> list[Path]:
    """The ``__pycache__`` folders of the installed packages (below ``root``: their parent, by
    default this one's) that hold compiled kernels (``*.nbi``)."""
    base = Path(__file__).resolve().parent.parent if root is None else root
    return sorted({p.parent for pkg in PACKAGES for p in (base / pkg).rglob("__pycache__/*.nbi")})


def _index_head(path: Path) -> tuple[str, bytes] | None:
    """(numba version, source stamp) of a numba cache index, None if unreadable."""
    try:
        with open(path, "rb") as f:
            version = pickle.load(f)
            stamp, _ = pickle.loads(f.read())
        return str(version), stamp
    except (OSError, EOFError, pickle.UnpicklingError, ValueError, TypeError, AttributeError, ImportError):
        return None


def seed_numba_cache(cache_dir: str | None = None, root: Path | None = None) -> int:
    """Copy the kernels shipped in the package into numba's NUMBA_CACHE_DIR (where numba looks
    for this package's cache when that is set): only indexes missing there or stale (another
    source or numba version), data files first. Returns the number of indexes copied."""
    cache_dir = os.environ.get("NUMBA_CACHE_DIR") if cache_dir is None else cache_dir
    dirs = shipped_kernel_dirs(root) if cache_dir else []
    if not dirs or not cache_dir:
        return 0
    import numba
    from numba.core.caching import _CacheLocator

    copied = 0
    for pyc in dirs:
        dest = Path(cache_dir) / _CacheLocator.get_suitable_cache_subpath(str(pyc.parent / "kernel.py"))
        if Path(os.path.realpath(dest)) == Path(os.path.realpath(pyc)):
            continue
        for index in sorted(pyc.glob("*.nbi")):
            head = _index_head(index)
            if head is None or head[0] != numba.__version__:
                continue  # built by another numba: useless here
            target = dest / index.name
            if target.exists() and _index_head(target) == head:
                continue
            try:
                dest.mkdir(parents=True, exist_ok=True)
                for data in pyc.glob(index.name[:-len(".nbi")] + ".*.nbc"):
                    shutil.copyfile(data, dest / data.name)
                shutil.copyfile(index, target)  # last: an index never names data not there yet
            except OSError:
                return copied  # an unwritable cache: numba compiles (or refuses) as it would have
            copied += 1
    return copied


def kernel_dispatchers() -> list:
    """Every compiled (numba) function of the package's modules that the live path imports."""
    from numba.core.registry import CPUDispatcher

    from . import decode, epochs, estimator, reset_policy, scoring, wire
    from .observer import _flight_kernel, change

    mods = (decode, epochs, estimator, reset_policy, scoring, wire, _flight_kernel, change)
    return [f for m in mods for f in vars(m).values() if isinstance(f, CPUDispatcher)]


def warm_kernels() -> float:
    """Load (without a cache: compile, about a minute on 2 cores) every compiled kernel the live
    path runs: the observer, the decoder and the input policy. Returns the seconds it took."""
    import time

    from . import decode, estimator
    from .observer import flight

    t0 = time.perf_counter()
    flight.warm_up()
    decode.warm_up()
    estimator.warm_up()
    return time.perf_counter() - t0


def compiled_counts() -> tuple[int, int]:
    """(loaded from the cache, compiled) signatures of the package's kernels, so far in this process."""
    hits = misses = 0
    for f in kernel_dispatchers():
        st = f.stats
        hits += sum(st.cache_hits.values())
        misses += sum(st.cache_misses.values())
    return hits, misses


def build_kernels(work: Path) -> float:
    """Compile the kernels of the live path and of a replay into the package's ``__pycache__``
    (what a wheel ships; ``setup.py`` calls it in its build folder). ``work``: a scratch folder
    (a short plant flight is written there and replayed). Returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    warm_kernels()
    from service.replay.run import ReplayOptions, replay_file
    from sitl_plant.cli import PlantOptions, PlantRunner

    tlog = work / "kernels.tlog"
    PlantRunner(PlantOptions(scenario="figure8", out="udpout:127.0.0.1:9", speed=0.0, duration_s=6.0, seed=1,
                             tlog=tlog, truth=work / "kernels.csv")).run()
    replay_file(tlog, ReplayOptions())
    return time.perf_counter() - t0
