import numpy as np

from tailorme.mesh.rbf import TriharmonicWarp, farthest_point_sampling


def test_fps_spreads_and_is_deterministic():
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(2000, 3))
    a = farthest_point_sampling(pts, 50)
    assert len(np.unique(a)) == 50 and a[0] == 0
    assert np.array_equal(a, farthest_point_sampling(pts, 50))
    # covering radius of FPS beats that of a random subset of the same size
    def cover(idx):
        return np.linalg.norm(pts[:, None] - pts[idx][None], axis=2).min(1).max()
    assert cover(a) < cover(rng.choice(2000, 50, replace=False))
    sub = np.arange(100, 300)
    assert np.isin(farthest_point_sampling(pts, 10, start=150, candidates=sub), sub).all()


def test_interpolates_and_reproduces_affine():
    rng = np.random.default_rng(1)
    c = rng.uniform(-1, 1, size=(200, 3))
    warp = TriharmonicWarp(c)
    d = rng.normal(size=(200, 3)) * 0.01
    assert np.abs(warp(c, d) - (c + d)).max() < 1e-9
    # an affine displacement field is reproduced everywhere (linear polynomial part)
    A = np.array([[0.1, 0.02, 0], [0, -0.05, 0.01], [0.03, 0, 0.2]])
    t = np.array([0.1, -0.2, 0.3])
    x = rng.uniform(-1, 1, size=(500, 3))
    assert np.abs(warp.displacement(x, c @ A.T + t) - (x @ A.T + t)).max() < 1e-8
    # batched coefficients and a reused basis agree with the plain call
    basis = warp.basis(x)
    both = warp.displacement(x, np.stack([d, 2 * d]), basis=basis)
    assert np.abs(both[1] - 2 * warp.displacement(x, d)).max() < 1e-10  # compiled single-set path sums in another order
