"""Farthest-point sampling (core.sampling) against its definition, on a point set large enough for the ball-query
updates (core.sampling.BALL_POINTS) and on a small one."""

import numpy as np
import pytest

from core import sampling
from core.sampling import BALL_POINTS, farthest_point_sampling


def _spy_trees(monkeypatch) -> list:
    built = []
    tree = sampling.cKDTree

    def spy(points):
        built.append(len(points))
        return tree(points)

    monkeypatch.setattr(sampling, "cKDTree", spy)
    return built


@pytest.mark.parametrize("n, seed", [(2 * BALL_POINTS, 0), (2 * BALL_POINTS, 7), (2000, 3)])
def test_each_sample_is_the_point_farthest_from_the_ones_before(n, seed, monkeypatch):
    """Points on a bumpy sphere (a surface, as the chain samples): sample 0 is the seeded start and each next
    sample maximises the distance to those before it, computed here the plain way (every point, every step); the
    large sets take the ball-query updates."""
    rng = np.random.default_rng(seed)
    directions = rng.standard_normal((n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * (1.0 + 0.1 * np.sin(5 * directions[:, :1]))
    built = _spy_trees(monkeypatch)
    samples = farthest_point_sampling(points, 400, seed=seed)
    assert built == ([n] if n >= BALL_POINTS else [])
    assert samples[0] == np.random.default_rng(seed).integers(n)
    assert len(np.unique(samples)) == 400
    nearest = np.linalg.norm(points - points[samples[0]], axis=1)
    for s in samples[1:]:
        assert nearest[s] == nearest.max()
        nearest = np.minimum(nearest, np.linalg.norm(points - points[s], axis=1))


def test_repeated_points_are_sampled_as_the_plain_definition_samples_them(monkeypatch):
    """100 distinct positions, each repeated 330 times (33 000 points, ball updates, distances reaching 0): the
    samples are those of the plain farthest-point loop (every point updated each step, the first maximum taken),
    the first 100 one copy of each position."""
    rng = np.random.default_rng(1)
    points = np.repeat(rng.standard_normal((100, 3)), 330, axis=0)
    built = _spy_trees(monkeypatch)
    samples = farthest_point_sampling(points, 150, seed=2)
    assert built == [len(points)]
    plain = [int(np.random.default_rng(2).integers(len(points)))]
    nearest = np.sum((points - points[plain[0]]) ** 2, axis=1)
    for _ in range(149):
        plain.append(int(np.argmax(nearest)))
        nearest = np.minimum(nearest, np.sum((points - points[plain[-1]]) ** 2, axis=1))
    assert np.array_equal(samples, plain)
    assert len(np.unique(samples[:100] // 330)) == 100


def test_all_points_when_more_samples_are_asked_than_there_are():
    assert np.array_equal(farthest_point_sampling(np.zeros((5, 3)), 9), np.arange(5))
