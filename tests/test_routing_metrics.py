"""Route metrics on hand-made routes."""

import numpy as np
import pytest

from maxent_jax.routing import metrics


def test_route_match_by_hand():
    length = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert metrics.route_match([0, 1, 2, 4], [0, 1, 2, 4], length) == 1.0
    # demo after origin: 1, 2, 4 (10 m); predicted shares 1 and 4 (7 m)
    assert metrics.route_match([0, 1, 2, 4], [0, 1, 3, 4], length) == pytest.approx(0.7)
    assert metrics.route_match([0, 1], [0, 3], length) == 0.0
    with pytest.raises(ValueError, match="no segment after its origin"):
        metrics.route_match([0], [0], length)


def test_summarize_counts_above_threshold():
    s = metrics.summarize(np.array([1.0, 0.95, 0.9, 0.5]), np.array([-1.0, -3.0]))
    assert s["match"] == pytest.approx(83.75)
    assert s["above90"] == pytest.approx(50.0)
    assert s["log_prob"] == pytest.approx(-2.0)
    assert metrics.summarize(np.array([0.2]))["log_prob"] is None
    with pytest.raises(ValueError, match="2 demonstrated routes but 1 predicted"):
        metrics.route_matches([[0, 1], [1, 2]], [[0, 1]], None)
