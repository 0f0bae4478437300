"""``maxent-jax gridworld`` (maxent_jax.demo) end to end on a tiny grid."""

import numpy as np

from maxent_jax import demo


def test_demo_prints_weights_with_standard_errors(capsys):
    out = demo.main(["--size", "3", "--demos", "60", "--horizon", "6", "--steps", "150", "--lr", "0.2"])
    text = capsys.readouterr().out
    assert "s.e." in text.splitlines()[1]
    se = out["se"]
    assert se.shape == (4,) and np.all(np.isfinite(se)) and np.all(se > 0)
    # printed beside each learned weight
    for name, w, e in zip(demo.FEATURE_NAMES, out["theta"], se):
        assert f"{name:>12}" in text and f"{w:8.3f} {e:7.3f}" in text
