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
