"""The numba cache purge (pipeodo.core.numba_cache) that the simulator package runs on import."""

from pathlib import Path

from pipeodo.core.numba_cache import STAMP_NAME, purge_stale_caches


def _package(tmp_path: Path) -> tuple[Path, Path, list[Path]]:
    pkg = tmp_path / "pkg"
    (pkg / "__pycache__").mkdir(parents=True)
    (pkg / "sub" / "__pycache__").mkdir(parents=True)
    dep = pkg / "geometry.py"
    dep.write_text("x = 1\n")
    caches = [pkg / "__pycache__" / "caller.f-1.py312.nbi", pkg / "sub" / "__pycache__" / "k.f-2.py312.1.nbc"]
    for f in caches:
        f.write_bytes(b"compiled")
    return pkg, dep, caches


def test_first_call_purges_and_a_second_with_the_same_sources_keeps_the_caches(tmp_path):
    pkg, dep, caches = _package(tmp_path)
    keep = pkg / "__pycache__" / "caller.cpython-312.pyc"
    keep.write_bytes(b"bytecode")
    assert purge_stale_caches(pkg, [dep])
    assert not any(f.exists() for f in caches)
    assert keep.exists()  # only numba's files go
    assert (pkg / "__pycache__" / STAMP_NAME).exists()
    for f in caches:
        f.write_bytes(b"compiled again")
    assert not purge_stale_caches(pkg, [dep])
    assert all(f.exists() for f in caches)


def test_a_changed_dependency_purges_every_cache_of_the_package(tmp_path):
    pkg, dep, caches = _package(tmp_path)
    purge_stale_caches(pkg, [dep])
    for f in caches:
        f.write_bytes(b"compiled")
    dep.write_text("x = 2\n")
    assert purge_stale_caches(pkg, [dep])
    assert not any(f.exists() for f in caches)


def test_a_missing_dependency_is_no_error(tmp_path):
    pkg, _, caches = _package(tmp_path)
    assert not purge_stale_caches(pkg, [pkg / "gone.py"])
    assert all(f.exists() for f in caches)


def test_the_simulator_stamps_its_dependencies_on_import():
    import pipeodo.services.sim as sim
    from pipeodo.core.numba_cache import dependency_hash

    here = Path(sim.__file__).parent
    stamp = here / "__pycache__" / STAMP_NAME
    deps = [here / f for f in sim.NUMBA_DEPENDENCIES]
    assert all(p.exists() for p in deps)
    assert stamp.read_text() == dependency_hash(deps)
