"""What a handful of navigation trials can tell apart: success intervals and paired tests between methods.

Every method of `gsat navigate --all` runs the same trials (start, goal and noise seeds), so two methods are
compared trial by trial: McNemar's exact test on the trials only one of them completed, and a sign test on
the trials where their collision counts differ. With 10 trials a success rate of 0.7 has a 95 % interval of
about 0.40-0.89, and 9/10 against 7/10 is no evidence either way.
"""

from __future__ import annotations

from collections.abc import Sequence

from scipy.stats import binomtest


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a success rate (default 95 %); (0, 1) without trials."""
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials, got {successes} of {trials}")
    ci = binomtest(successes, trials).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def exact_two_sided(k: int, n: int) -> float:
    """Two-sided exact binomial p-value of k of n discordant outcomes under p = 0.5 (1.0 when n = 0)."""
    return 1.0 if n == 0 else float(binomtest(k, n, 0.5).pvalue)


def paired_comparison(success_a: Sequence[bool], success_b: Sequence[bool], collisions_a: Sequence[int],
                      collisions_b: Sequence[int]) -> dict:
    """Method a against method b on the same trials (lists in trial order, one entry per trial).

    success: trials both / only a / only b / neither completed, and McNemar's exact p on the discordant ones;
    collisions: trials where a collided less / more often than b, the sign test's p, and the mean difference
    a - b per trial.
    """
    n = len(success_a)
    if not (len(success_b) == len(collisions_a) == len(collisions_b) == n):
        raise ValueError("paired_comparison: the four sequences must hold one entry per trial each")
    pairs = list(zip(success_a, success_b, collisions_a, collisions_b, strict=True))
    only_a = sum(bool(a) and not bool(b) for a, b, _, _ in pairs)
    only_b = sum(bool(b) and not bool(a) for a, b, _, _ in pairs)
    both = sum(bool(a) and bool(b) for a, b, _, _ in pairs)
    fewer = sum(ca < cb for _, _, ca, cb in pairs)
    more = sum(ca > cb for _, _, ca, cb in pairs)
    diff = (sum(collisions_a) - sum(collisions_b)) / n if n else 0.0
    return {
        "trials": n,
        "both_succeeded": both,
        "only_a_succeeded": only_a,
        "only_b_succeeded": only_b,
        "neither_succeeded": n - both - only_a - only_b,
        "success_p_mcnemar": round(exact_two_sided(min(only_a, only_b), only_a + only_b), 4),
        "fewer_collisions": fewer,
        "more_collisions": more,
        "collisions_p_sign": round(exact_two_sided(min(fewer, more), fewer + more), 4),
        "collisions_mean_diff": round(diff, 3),
    }


def comparison_line(name_a: str, name_b: str, c: dict) -> str:
    """One sentence of a `paired_comparison`."""
    return (f"{name_a} vs {name_b} on the same {c['trials']} trials: only {name_a} succeeded in "
            f"{c['only_a_succeeded']}, only {name_b} in {c['only_b_succeeded']} (exact McNemar p = "
            f"{c['success_p_mcnemar']:.3g}); {name_a} collided less in {c['fewer_collisions']}, more in "
            f"{c['more_collisions']} (sign test p = {c['collisions_p_sign']:.3g}; "
            f"{c['collisions_mean_diff']:+.2f} collisions per trial)")
