"""On-disk caches (tailorme.cache): keyed by their inputs, complete or absent, never stale."""

import numpy as np
import scipy.linalg as sla

from tailorme.cache import cached_arrays
from tailorme.mesh.rbf import TriharmonicWarp, fps_warp


def test_cached_arrays_build_once_and_read_back_in_memory_order(tmp_path, monkeypatch):
    monkeypatch.setenv("TAILORME_CACHE", str(tmp_path))
    calls = []
    lu = np.asfortranarray(np.arange(12.0).reshape(3, 4))

    def build():
        calls.append(1)
        return {"lu": lu, "idx": np.arange(5, dtype=np.int32)}

    a = cached_arrays("t", ("x", "1"), build)
    b = cached_arrays("t", ("x", "1"), build)
    assert len(calls) == 1
    assert np.array_equal(b["lu"], lu) and b["lu"].flags.f_contiguous
    assert b["idx"].dtype == np.int32 and np.array_equal(b["idx"], a["idx"])
    b["lu"][0, 0] = 99.0  # copy-on-write: the file keeps its value
    assert cached_arrays("t", ("x", "1"), build)["lu"][0, 0] == 0.0
    cached_arrays("t", ("x", "2"), build)  # other inputs, other entry
    assert len(calls) == 2
    (next(tmp_path.glob("t-*")) / "lu.npy").write_bytes(b"damaged")
    cached_arrays("t", ("x", "1"), build)
    cached_arrays("t", ("x", "2"), build)
    assert len(calls) == 3  # the damaged entry (only) was built again
    assert not list(tmp_path.glob(".*"))  # no temporary folder left behind


def test_cached_warp_factor_warps_as_a_fresh_one(tmp_path, monkeypatch):
    monkeypatch.setenv("TAILORME_CACHE", str(tmp_path))
    rng = np.random.default_rng(1)
    rest = rng.normal(size=(300, 3))
    groups = [(np.arange(100), 20), (np.arange(300), 40)]
    fresh_c, fresh = fps_warp(rest, groups)
    for _ in range(2):  # built and cached, then read back memory-mapped
        c, warp = fps_warp(rest, groups, cache=("test", "warp"))
        assert np.array_equal(c, fresh_c)
        d = rng.normal(scale=0.01, size=(len(c), 3))
        pts = rng.normal(size=(50, 3))
        assert np.allclose(warp.displacement(pts, d), fresh.displacement(pts, d), atol=1e-12)
        assert np.allclose(warp.displacement(rest[c], d), d, atol=1e-9)  # interpolates
    lu, piv = sla.lu_factor(np.eye(4))
    try:
        TriharmonicWarp(rest[:5], (lu, piv))
    except ValueError as exc:
        assert "does not fit 5 centres" in str(exc)
    else:
        raise AssertionError("a factor of the wrong size was accepted")


def test_template_bones_read_from_the_cache_as_parsed(template, tmp_path, monkeypatch):
    """The bones OBJ is parsed once per machine; the cached arrays give the same mesh (parts
    and names included) without parsing it again."""
    import tailorme.core.template as tm
    from tailorme.core.io import read_mesh

    monkeypatch.setenv("TAILORME_CACHE", str(tmp_path))
    parsed = read_mesh(template.path / "template_male_bones.obj")
    calls = []
    monkeypatch.setattr(tm, "read_mesh", lambda p: calls.append(p) or read_mesh(p))
    old = template.forget("bones")
    try:
        first = template.bones
        template.forget("bones")
        again = template.bones
    finally:
        template.forget("bones")
        if old is not None:
            template.derived("bones", lambda: old)
    assert len(calls) == 1 and len(list(tmp_path.glob("bones-*"))) == 1
    for b in (first, again):
        assert np.array_equal(b.vertices, parsed.vertices) and b.vertices.dtype == np.float64
        assert np.array_equal(b.faces, parsed.faces) and b.faces.dtype == np.int64
        assert b.parts == parsed.parts and len(b.parts) == 132
