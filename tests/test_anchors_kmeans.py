"""k-means: determinism, known answers on separated clusters, errors, and objective vs scikit-learn."""
import numpy as np
import pytest

from ddeval.anchors.kmeans import assign, inertia, kmeans
from ddeval.errors import InputError


def _blobs(seed=0, centres=((0, 0), (10, 0), (0, 10), (10, 10), (-10, 5)), n=60, scale=0.2):
    rng = np.random.default_rng(seed)
    c = np.asarray(centres, dtype=float)
    pts = np.concatenate([ci + scale * rng.normal(size=(n, c.shape[1])) for ci in c])
    return pts, c


def test_same_seed_is_bit_identical():
    x = np.random.default_rng(3).normal(size=(400, 4))
    a = kmeans(x, 7, seed=11, n_init=3)
    b = kmeans(x, 7, seed=11, n_init=3)
    assert a.centers.tobytes() == b.centers.tobytes()
    assert np.array_equal(a.labels, b.labels) and a.inertia == b.inertia


def test_different_seed_runs_other_restarts():
    x = np.random.default_rng(3).normal(size=(400, 4))
    a = kmeans(x, 7, seed=1, n_init=2, breathe=0, refine_iter=0)
    b = kmeans(x, 7, seed=2, n_init=2, breathe=0, refine_iter=0)
    assert not np.array_equal(a.restart_inertia, b.restart_inertia)


def test_recovers_separated_centres():
    x, c = _blobs()
    res = kmeans(x, len(c), seed=0, n_init=2)
    # every true centre has a found centre within 0.1 m, one to one
    d = np.linalg.norm(res.centers[:, None] - c[None], axis=-1)
    assert np.all(d.min(axis=0) < 0.1)
    assert len(set(d.argmin(axis=0))) == len(c)
    assert np.all(res.counts == 60)
    # the inertia equals the within-cluster scatter of the true partition
    truth = np.repeat(np.arange(len(c)), 60)
    means = np.stack([x[truth == j].mean(0) for j in range(len(c))])
    assert res.inertia == pytest.approx(((x - means[truth]) ** 2).sum(), rel=1e-12)


def test_tiny_exact_case():
    x = np.array([[0.0], [1.0], [10.0], [11.0], [12.0]])
    res = kmeans(x, 2, seed=0, n_init=1)
    assert sorted(res.centers[:, 0].tolist()) == pytest.approx([0.5, 11.0])
    assert res.inertia == pytest.approx(0.25 * 2 + 2.0)


def test_assign_and_inertia_helpers():
    x = np.array([[0.0, 0.0], [3.0, 4.0]])
    labels, d2 = assign(x, np.array([[0.0, 0.0], [3.0, 0.0]]))
    assert labels.tolist() == [0, 1] and d2.tolist() == pytest.approx([0.0, 16.0])
    assert inertia(x, np.array([[0.0, 0.0]])) == pytest.approx(25.0)


def test_duplicates_and_too_few_points():
    x = np.zeros((10, 2))
    x[5:] = 1.0
    with pytest.raises(InputError, match="distinct"):
        kmeans(x, 3, n_init=1)
    with pytest.raises(InputError, match="at least K=20 samples"):
        kmeans(x, 20)
    with pytest.raises(InputError, match="finite"):
        kmeans(np.array([[np.nan, 0.0], [1.0, 1.0]]), 1)


def test_empty_cluster_is_reseeded():
    # Lloyd would empty a cluster here: start from two centres, one far from all data
    from ddeval.anchors.kmeans import _lloyd

    x = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 0.0], [5.1, 0.0]])
    x_sq = (x ** 2).sum(1)
    centers, labels, _ = _lloyd(x, x_sq, np.array([[2.5, 0.0], [100.0, 100.0]]), 50, 0.0)
    assert np.all(np.bincount(labels, minlength=2) > 0)
    assert sorted(centers[:, 0].tolist()) == pytest.approx([0.05, 5.05])


def _datasets():
    rng = np.random.default_rng(2024)
    yield "uniform2d", rng.uniform(size=(800, 2)), 6
    yield "gauss12d", rng.normal(size=(600, 12)), 6
    yield "gauss3d_k15", rng.normal(size=(1000, 3)) * [20.0, 30.0, 1.0], 15
    x, c = _blobs(seed=5, n=80, scale=0.8)
    yield "blobs", x, len(c)
    # trajectory-like data: 12-D cumulative walks with a few speed/turn modes
    speed = rng.choice([0.0, 2.0, 5.0, 8.0], size=900)[:, None]
    turn = rng.normal(scale=0.05, size=(900, 1))
    t = np.arange(1, 7)[None]
    walk = np.stack([speed * np.sin(turn * t) * t / 2, speed * t / 2], axis=-1)
    walk += rng.normal(scale=0.2, size=(900, 6, 2))
    yield "trajectories", walk.reshape(900, 12), 6


@pytest.mark.parametrize("name,x,k", list(_datasets()), ids=[d[0] for d in _datasets()])
def test_objective_not_worse_than_sklearn(name, x, k):
    cluster = pytest.importorskip("sklearn.cluster")
    ours = inertia(x, kmeans(x, k, seed=0).centers)
    ref = inertia(x, cluster.KMeans(n_clusters=k, n_init=10, random_state=0).fit(x).cluster_centers_)
    assert ours <= ref * (1 + 1e-6), f"{name}: ours {ours} vs sklearn {ref}"
