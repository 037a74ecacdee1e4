"""The flow-fit bench's summary statistics: the Wilson interval of a coverage fraction
and the paired bootstrap interval of a ratio of means over truths."""
import numpy as np
import pytest

from services.flow_fit.bench import _paired_ratio_ci
from shared.scenario import wilson_interval, wilson_lower


def test_wilson_interval_matches_the_textbook_value():
    lo, hi = wilson_interval(8, 10)           # Wilson (1927); e.g. Newcombe 1998, table I: 0.490-0.943
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_lower(8, 10) == lo
    lo0, hi0 = wilson_interval(0, 24)
    assert lo0 == pytest.approx(0.0, abs=1e-12) and 0.13 < hi0 < 0.15
    with pytest.raises(ValueError):
        wilson_interval(1, 0)


def test_paired_ratio_interval_is_exact_for_proportional_methods_and_brackets_the_ratio():
    rng = np.random.default_rng(3)
    b = rng.uniform(5, 50, 16)
    assert _paired_ratio_ci(list(2 * b), list(b)) == pytest.approx([2.0, 2.0])   # pairing removes the truths' spread
    a = b * rng.uniform(0.7, 1.3, 16)
    lo, hi = _paired_ratio_ci(list(a), list(b))
    assert lo < a.mean() / b.mean() < hi
    assert _paired_ratio_ci([None, 1.0, 2.0], [1.0, 1.0, 1.0]) is not None          # a missing value is left out
    assert _paired_ratio_ci([1.0], [1.0]) is None
