"""Success intervals and paired tests of the navigation benchmark against hand computations."""

import pytest

from gsat.nav_stats import comparison_line, exact_two_sided, paired_comparison, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(7, 10)  # p = 0.7, z = 1.96: centre 0.6445, half-width 0.2477
    assert lo == pytest.approx(0.3968, abs=1e-4) and hi == pytest.approx(0.8922, abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo20, hi20 = wilson_interval(14, 20)  # more trials, same rate: a narrower interval around it
    assert lo < lo20 < 0.7 < hi20 < hi
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


def test_exact_two_sided_binomial():
    assert exact_two_sided(0, 5) == pytest.approx(2 / 32)
    assert exact_two_sided(1, 8) == pytest.approx(2 * 9 / 256)
    assert exact_two_sided(3, 6) == pytest.approx(1.0)
    assert exact_two_sided(0, 0) == 1.0


def test_paired_comparison_counts_discordant_trials():
    a_ok = [True, True, True, False, True, True]
    b_ok = [True, False, False, False, False, True]
    a_col = [0, 0, 1, 2, 0, 0]
    b_col = [1, 3, 1, 0, 2, 0]
    c = paired_comparison(a_ok, b_ok, a_col, b_col)
    assert (c["both_succeeded"], c["only_a_succeeded"], c["only_b_succeeded"], c["neither_succeeded"]) == (2, 3, 0, 1)
    assert c["success_p_mcnemar"] == pytest.approx(0.25)  # 3 of 3 discordant: 2 / 8
    assert (c["fewer_collisions"], c["more_collisions"]) == (3, 1)
    assert c["collisions_p_sign"] == pytest.approx(0.625)  # 1 of 4: 2 * 5 / 16
    assert c["collisions_mean_diff"] == pytest.approx((3 - 7) / 6, abs=1e-3)
    line = comparison_line("gsat", "dem-trav", c)
    assert "only gsat succeeded in 3, only dem-trav in 0" in line and "p = 0.25" in line
    with pytest.raises(ValueError, match="one entry per trial"):
        paired_comparison(a_ok, b_ok[:-1], a_col, b_col)
