"""Build hook: the default configuration ships inside the package (metadata is in pyproject.toml).

``config/`` is the documented copy and the one source: a build copies every ``config/*.toml`` and
the systemd unit into ``service/_defaults/`` and every ``config/scenarios/*.toml`` into
``sitl_plant/_scenarios/`` (globs: a new file there ships without being listed anywhere). An
installed package reads those copies; a checkout or an editable install reads ``config/``.

The build also compiles the observer's kernels into the build folder (``service.runtime.
build_kernels``: numba's cache, keyed by source content and CPU), so that the wheel ships them and
an install on this machine serves at once instead of compiling for a minute. It needs the runtime
dependencies in the build environment: ``pip wheel --no-build-isolation .`` (or ``pip install
--no-build-isolation .``) in an environment that has them, as ``scripts/bench start`` and
tests/test_install.py build; an isolated build has only setuptools, so it says so and the wheel
ships without them (the first run compiles, as before); so does PI_OBSERVER_BUILD_KERNELS=0.
"""

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
# (folder of the checkout, glob, package folder it is copied to)
BUNDLED = (("config", "*.toml", "service/_defaults"), ("config", "*.service", "service/_defaults"),
           ("config/scenarios", "*.toml", "sitl_plant/_scenarios"))


def bundled_files() -> list[tuple[Path, str]]:
    """(source file, destination relative to the build's lib folder) of every bundled default."""
    return [(f, f"{dest}/{f.name}") for src, pattern, dest in BUNDLED for f in sorted((ROOT / src).glob(pattern))]


class BuildPyWithDefaults(build_py):
    """build_py, plus the copies of config/ into the packages."""

    def run(self) -> None:
        super().run()
        for src, rel in bundled_files():
            out = Path(self.build_lib) / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, out)
        if not getattr(self, "editable_mode", False):  # an editable install's kernels cache in the checkout
            self.kernels = build_kernels(Path(self.build_lib).resolve())

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return (super().get_outputs(include_bytecode) + [str(Path(self.build_lib) / rel) for _, rel in bundled_files()]
                + [str(p) for p in getattr(self, "kernels", [])])


def build_kernels(lib: Path) -> list[Path]:
    """Compile the kernels in ``lib`` (the build folder) with this interpreter; the cache files
    written there (empty when it could not: said on stderr, the build goes on)."""
    if os.environ.get("PI_OBSERVER_BUILD_KERNELS", "1") == "0":
        print("pi-observer build: PI_OBSERVER_BUILD_KERNELS=0: kernels not compiled", file=sys.stderr)
        return []
    seeded = _seed_from_tree(lib)
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_DISABLE_JIT")}
    env.update(PYTHONPATH=str(lib), PYTHONDONTWRITEBYTECODE="1")
    with tempfile.TemporaryDirectory() as work:
        # the build folder's packages, not an editable install's (its finder comes first in meta_path)
        code = ("import pathlib, sys; lib = pathlib.Path(sys.argv[2]).resolve(); sys.path.insert(0, str(lib)); "
                "sys.meta_path[:] = [f for f in sys.meta_path if '__editable__' not in getattr(f, '__module__', '')]; "
                "import service; assert lib in pathlib.Path(service.__file__).resolve().parents, service.__file__; "
                "from service.runtime import build_kernels; print(round(build_kernels(pathlib.Path(sys.argv[1]))))")
        try:
            r = subprocess.run([sys.executable, "-c", code, work, str(lib)], cwd=work, env=env, capture_output=True,
                               text=True, timeout=1800)
        except (OSError, subprocess.TimeoutExpired) as e:
            print(f"pi-observer build: kernels not compiled ({e}); the first run compiles them", file=sys.stderr)
            return []
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or ["?"])[-1]
        print(f"pi-observer build: kernels not compiled ({tail}); the first run compiles them", file=sys.stderr)
        return []
    files = sorted(p for ext in ("nbi", "nbc") for p in lib.rglob(f"__pycache__/*.{ext}"))
    print(f"pi-observer build: {len(files)} kernel cache files ({seeded} already compiled in the source tree) "
          f"ready in {r.stdout.strip()} s", file=sys.stderr)
    return files


KERNEL_PACKAGES = ("service", "pi_common", "sitl_plant")  # as service.runtime.PACKAGES


def _seed_from_tree(lib: Path) -> int:
    """Copy the kernels a checkout already compiled (its packages' __pycache__/*.nbi|*.nbc) into the
    build folder: numba checks each against the source's content and the CPU, so valid ones load
    and the build compiles only the rest. How many files."""
    n = 0
    for pkg in KERNEL_PACKAGES:
        for f in sorted((ROOT / pkg).rglob("__pycache__/*.nb[ic]")):
            out = lib / f.relative_to(ROOT)
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, out)
            n += 1
    return n


setup(cmdclass={"build_py": BuildPyWithDefaults})
