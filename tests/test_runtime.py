"""service/runtime.py: numba's cache goes to the service's state directory when numba has no
writable place of its own (the systemd sandbox: read-only package, no home)."""

from __future__ import annotations

from service import runtime


def test_state_directory_is_used_when_numba_could_not_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(runtime, "_numba_would_cache", lambda: False)
    env = {"STATE_DIRECTORY": f"{tmp_path / 'state'}:{tmp_path / 'other'}"}
    assert runtime.ensure_numba_cache(env) == str(tmp_path / "state" / "numba-cache")
    cache = tmp_path / "state" / "numba-cache"
    assert env["NUMBA_CACHE_DIR"] == str(cache) and cache.is_dir()


def test_an_explicit_setting_or_a_working_default_is_left_alone(tmp_path, monkeypatch):
    env = {"NUMBA_CACHE_DIR": "/somewhere", "STATE_DIRECTORY": str(tmp_path)}
    assert runtime.ensure_numba_cache(env) is None and env["NUMBA_CACHE_DIR"] == "/somewhere"
    monkeypatch.setattr(runtime, "_numba_would_cache", lambda: True)
    env = {"STATE_DIRECTORY": str(tmp_path)}
    assert runtime.ensure_numba_cache(env) is None and "NUMBA_CACHE_DIR" not in env


def test_unwritable_state_directory_falls_back_to_a_private_temporary_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(runtime, "_numba_would_cache", lambda: False)
    monkeypatch.setattr(runtime.tempfile, "gettempdir", lambda: str(tmp_path))
    env = {"STATE_DIRECTORY": "/proc/pi-observer-no-such-dir"}
    chosen = runtime.ensure_numba_cache(env)
    assert chosen is not None and chosen.startswith(str(tmp_path / "pi-observer-numba-"))


def _index(path, stamp: bytes, version: str | None = None) -> None:
    """A numba cache index as numba 0.68 writes one: its version, then (source stamp, overloads)."""
    import pickle

    import numba

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(version or numba.__version__, f, protocol=-1)
        f.write(pickle.dumps((stamp, {("sig",): path.name[:-4] + ".1.nbc"})))


def test_shipped_kernels_seed_numbas_cache_dir_once_and_replace_stale_ones(tmp_path):
    """The kernels a wheel ships (the packages' __pycache__) are copied where numba looks when
    NUMBA_CACHE_DIR is set (its own path rule), index last; not again when there; a stale index
    (another source) is replaced; one from another numba is not copied."""
    from numba.core.caching import _CacheLocator

    root = tmp_path / "site"
    pyc = root / "service" / "observer" / "__pycache__"
    _index(pyc / "k.f-10.py311.nbi", b"new source")
    (pyc / "k.f-10.py311.1.nbc").write_bytes(b"code")
    _index(pyc / "k.g-20.py311.nbi", b"new source", version="0.1.0")
    (pyc / "k.g-20.py311.1.nbc").write_bytes(b"old numba's code")
    cache = tmp_path / "numba-cache"
    dest = cache / _CacheLocator.get_suitable_cache_subpath(str(pyc.parent / "k.py"))
    assert runtime.seed_numba_cache(str(cache), root=root) == 1
    assert (dest / "k.f-10.py311.1.nbc").read_bytes() == b"code"
    assert (dest / "k.f-10.py311.nbi").read_bytes() == (pyc / "k.f-10.py311.nbi").read_bytes()
    assert not (dest / "k.g-20.py311.nbi").exists()
    assert runtime.seed_numba_cache(str(cache), root=root) == 0  # already there
    _index(dest / "k.f-10.py311.nbi", b"old source")
    assert runtime.seed_numba_cache(str(cache), root=root) == 1  # stale: replaced
    assert (dest / "k.f-10.py311.nbi").read_bytes() == (pyc / "k.f-10.py311.nbi").read_bytes()
    assert runtime.seed_numba_cache("", root=root) == 0  # no cache dir: nothing to seed
