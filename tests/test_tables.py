from torchrl_hcg.utils.tables import budget_table


def _rows(*values, every=1000):
    return [{"env_steps": every * (i + 1), "eval/success_rate": v} for i, v in enumerate(values)]


def test_budget_cells_use_the_seeds_that_reached_them():
    runs = {
        ("Push", "her"): [_rows(0.0, 0.2, 0.6, 1.0), _rows(0.2, 0.2, 0.2, 0.4), _rows(0.0, 0.0)],
        ("Push", "hcg"): [_rows(0.1, 0.3)],
    }
    head, rule, hcg, her = budget_table(runs, [2000, 4000])
    assert head == ("| task | method | seeds | 2k | 4k | AUC to 2k | AUC to 4k | AUC (to last common step) "
                    "| wall min (steps) per seed |")
    assert rule.count("---") == 3 + 2 * 2 + 2
    # her at 2k: seeds 0.2, 0.2, 0.0 -> median 0.2, std sqrt(((0.2-0.1333)^2*2 + 0.1333^2)/3)
    cells = [c.strip() for c in her.strip("|").split("|")]
    assert cells[:3] == ["Push", "her", "3"]
    assert cells[3] == "0.20 ± 0.09"
    # at 4k only two seeds: median of (1.0, 0.4) = 0.7, std 0.3
    assert cells[4] == "0.70 ± 0.30 (2/3)"
    # AUC to 2k: medians (0.0, 0.2) -> 0.1; to 4k over the two seeds: medians 0.1, 0.2, 0.4, 0.7 -> 0.35
    assert cells[5] == "0.100" and cells[6] == "0.350 (2/3)"
    assert cells[7] == "0.100 (to 2000)"
    assert [c.strip() for c in hcg.strip("|").split("|")][3:] == [
        "0.30 ± 0.00", "–", "0.200", "–", "0.200 (to 2000)", "–"
    ]


def test_max_steps_and_off_grid_budgets():
    runs = {("T", "her"): [_rows(0.5, 1.0, every=500)]}
    runs[("T", "her")][0][-1]["wall_time"] = 90.0
    # 700 is not an evaluation step: no cell; a budget beyond max_steps is blank
    _, _, row = budget_table(runs, [700, 1000, 2000], max_steps=1000)
    assert [c.strip() for c in row.strip("|").split("|")][3:] == [
        "–", "1.00 ± 0.00", "–", "–", "0.750", "–", "0.750 (to 1000)", "1.5 (1k)"
    ]


def test_window_means_per_seed_and_over_seeds():
    import pytest

    from torchrl_hcg.utils.tables import window_table

    runs = {("Push", "her"): [_rows(0.0, 0.2, 0.6, 1.0), _rows(0.2, 0.2, 0.2, 0.4), _rows(0.0, 0.0, 0.5)],
            ("Push", "hcg"): [_rows(0.1)]}
    head, rule, hcg, her = window_table(runs, 2000, 4000)
    assert head == "| task | method | seeds | mean over (2k, 4k] per seed | mean ± std over seeds |"
    # seed 0: (0.6 + 1.0) / 2 = 0.8; seed 1: (0.2 + 0.4) / 2 = 0.3; seed 2 stopped at 3k -> left out
    assert her == "| Push | her | 2/3 | 0.80, 0.30, – | 0.55 ± 0.25 |"
    assert hcg == "| Push | hcg | 0/1 | – | – |"
    with pytest.raises(ValueError, match="hi > lo"):
        window_table(runs, 3000, 3000)


def test_steps_to_reach_interpolates_and_censors_at_the_budget():
    import math

    from torchrl_hcg.utils.tables import steps_to_reach

    # 0.3 at 2k, 0.7 at 3k: 0.5 is reached half way, at 2.5k
    assert steps_to_reach(_rows(0.1, 0.3, 0.7), 0.5, budget=3000) == 2500.0
    # an evaluation exactly at the threshold is where it is reached (0.5 at 2k)
    assert steps_to_reach(_rows(0.1, 0.5, 0.9), 0.5, budget=3000) == 2000.0
    # reached at the first evaluation: from (0, 0), 0.8 at 1k -> 0.5 at 625 steps
    assert steps_to_reach(_rows(0.8), 0.5, budget=1000) == 625.0
    # rows in any order; rows past the budget do not count (0.9 at 4k > budget 3k): censored
    rows = _rows(0.1, 0.2, 0.3, 0.9)[::-1]
    assert steps_to_reach(rows, 0.5, budget=4000) == 3000 + 0.2 / 0.6 * 1000
    assert steps_to_reach(rows, 0.5, budget=3000) == math.inf
    # a run stopped at 2k without reaching it says nothing about a 3k budget
    assert steps_to_reach(_rows(0.1, 0.2), 0.5, budget=3000) is None
    # a success of None (an evaluation not logged) is skipped
    assert steps_to_reach([*_rows(0.1), {"env_steps": 2000, "eval/success_rate": None},
                           {"env_steps": 3000, "eval/success_rate": 0.9}], 0.5, budget=3000) == 2000.0


def test_reach_table_counts_censored_seeds_as_ties():
    from torchrl_hcg.utils.tables import reach_table_rows

    runs = {
        ("Push", "her"): [_rows(0.1, 0.6, 0.9), _rows(0.1, 0.2, 0.3), _rows(0.0, 0.0)],  # 1.8k, never, stopped
        ("Push", "hcg"): [_rows(0.1, 0.2, 0.3), _rows(0.1, 0.3, 0.4)],  # never, never
        ("Push", "ebp"): [_rows(0.5, 0.5, 0.5), _rows(0.1, 0.5, 0.5), _rows(0.1, 0.9, 1.0)],  # 1k, 2k, 1.5k
    }
    head, rule, ebp, hcg, her = reach_table_rows(runs, 0.5, 3000, reps=200)
    assert head == "| task | method | seeds reaching 0.5 by 3k | env steps to 0.5 | P(sooner than her) [95% CI] |"
    cells = lambda line: [c.strip() for c in line.strip("|").split("|")]  # noqa: E731
    # her: 0.1 at 1k, 0.6 at 2k -> 1k + 0.4/0.5 * 1k = 1.8k; the run stopped at 2k is left out
    assert cells(her)[2:] == ["1/2", "> 3k (median)", "–"]
    # hcg never reaches it: each of its seeds ties with her's censored seed (1/2) and loses to 1.8k (0)
    assert cells(hcg)[2:4] == ["0/2", "> 3k (median)"] and cells(hcg)[4].startswith("0.25 [")
    # ebp: 1k (0.5 at 1k from (0, 0)), 2k, 1.5k: IQM of 3 values = their mean 1.5k; each is sooner than 1.8k
    # except 2k, and sooner than never: P = (2 + 1 + 2) / 6
    assert cells(ebp)[2] == "3/3" and cells(ebp)[3].startswith("1500 [1000, 2000]")
    assert cells(ebp)[4].startswith(f"{5 / 6:.2f} [")


def test_reach_table_gives_each_seeds_wall_minutes_when_logged():
    from torchrl_hcg.utils.tables import reach_table_rows, wall_to_reach

    def timed(*v, minutes_per_eval):
        return [{**r, "wall_time": 60.0 * minutes_per_eval * (i + 1)} for i, r in enumerate(_rows(*v))]

    # seed 0: 0.3 at 2k (20 min), 0.7 at 3k (30 min) -> 0.5 at 25 min; seed 1 never; seed 2: 0.5 at 1k (5 min)
    runs = {("Push", "her"): [timed(0.1, 0.3, 0.7, minutes_per_eval=10), timed(0.1, 0.2, 0.3, minutes_per_eval=10),
                              timed(0.5, 0.9, 1.0, minutes_per_eval=5)]}
    head, rule, her = reach_table_rows(runs, 0.5, 3000, reps=50)
    assert head.endswith("| wall min to 0.5 per seed |") and rule.count("---") == 6
    assert her.endswith("| 25, –, 5 |")
    assert wall_to_reach(runs[("Push", "her")][0], 0.5, budget=2000) is None  # 0.7 comes after the budget
    assert wall_to_reach(_rows(0.9), 0.5, budget=1000) is None  # no wall_time logged
