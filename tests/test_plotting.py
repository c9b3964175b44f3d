import json

import pytest

from torchrl_hcg.utils.plotting import curve_stats, load_runs, plot_curves, plot_success


def _write(root, task, method, seed, values):
    d = root / task / method / f"seed{seed}"
    d.mkdir(parents=True)
    rows = [{"env_steps": 1000 * (i + 1), "eval/success_rate": v} for i, v in enumerate(values)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_curves_median_std_and_png(tmp_path):
    _write(tmp_path, "T", "her", 0, [0.0, 0.2, 0.4])
    _write(tmp_path, "T", "her", 1, [0.0, 0.4, 0.6])
    _write(tmp_path, "T", "her", 2, [0.2, 0.6])  # shorter run: only common steps count
    _write(tmp_path, "T", "hcg", 0, [0.5, 1.0, 1.0])
    runs = load_runs(tmp_path)
    assert sorted(runs) == [("T", "hcg"), ("T", "her")]
    xs, med, std, table = curve_stats(runs[("T", "her")])
    assert xs.tolist() == [1000, 2000]
    assert med.tolist() == [0.0, 0.4]
    assert abs(std[1] - (((0.2 - 0.4) ** 2 + 0 + (0.6 - 0.4) ** 2) / 3) ** 0.5) < 1e-9
    out = plot_curves(runs, tmp_path / "fig.png")
    assert out.exists() and out.read_bytes()[:4] == b"\x89PNG"
    single = plot_success(runs[("T", "hcg")][0], tmp_path / "s.png")
    assert single.exists()


@pytest.mark.slow
def test_plot_results_script_figure3_and_table(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    for method, vals in {"her": [0.0, 0.2], "hcg": [0.1, 0.5], "hcg,hcg.lipschitz=1": [0.0, 0.9],
                         "hcg,hcg.lipschitz=20": [0.1, 0.3]}.items():
        for seed in (0, 1):
            _write(tmp_path, "T", method, seed, vals)
    (tmp_path / "T" / "hcg" / "seed0" / "config.yaml").write_text("hcg:\n  lipschitz: 5.0\n")
    script = Path(__file__).resolve().parents[1] / "recipes" / "plot_results.py"
    out = subprocess.run([sys.executable, str(script), str(tmp_path), str(tmp_path / "f2.png"), "--budgets", "2000",
                          "--ablation", "hcg.lipschitz", "--wandb", "disabled"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "f2.png").exists() and (tmp_path / "f2_ablation.png").exists()
    lines = out.stdout.splitlines()
    assert "| T | hcg | 2 | 0.50 ± 0.00 | 0.300 | 0.300 (to 2000) | – |" in lines  # Figure 2 rows: no variants
    assert "| T | hcg,hcg.lipschitz=1 | 2 | 0.90 ± 0.00 | 0.450 | 0.450 (to 2000) | – |" in lines
    runs = __import__("torchrl_hcg.utils.plotting", fromlist=["ablation_runs"]).ablation_runs(tmp_path, "hcg.lipschitz")
    assert [m for _, m in runs] == ["hcg lipschitz=1", "hcg lipschitz=5.0 (default)", "hcg lipschitz=20", "her"]


def test_ablation_keeps_only_tasks_with_a_variant(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_hcg.utils.plotting import ablation_runs

    for task in ("A", "B", "C"):  # base and reference on three tasks, the variant on A and C
        for method in ("her", "hcg") + (("hcg,hcg.curriculum=false",) if task != "B" else ()):
            _write(tmp_path, task, method, 0, [0.0, 0.5 if task == "C" else 0.2])
        (tmp_path / task / "hcg" / "seed0" / "config.yaml").write_text("hcg:\n  curriculum: true\n")
    runs = ablation_runs(tmp_path, "hcg.curriculum")
    assert sorted({t for t, _ in runs}) == ["A", "C"]
    assert [m for t, m in runs if t == "A"] == ["hcg curriculum=True (default)", "hcg curriculum=false", "her"]
    script = Path(__file__).resolve().parents[1] / "recipes" / "plot_results.py"
    out = subprocess.run([sys.executable, str(script), str(tmp_path), str(tmp_path / "f2.png"), "--tasks", "A",
                          "--budgets", "2000", "--ablation", "hcg.curriculum", "--wandb", "disabled"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if "curriculum=false" in line]
    assert rows == ["| A | hcg,hcg.curriculum=false | 1 | 0.20 ± 0.00 | 0.100 | 0.100 (to 2000) | – |"]


def test_load_runs_leaves_out_a_line_being_written(tmp_path):
    _write(tmp_path, "T", "her", 0, [0.1, 0.3])
    path = tmp_path / "T" / "her" / "seed0" / "metrics.jsonl"
    path.write_text(path.read_text() + '{"env_steps": 30')  # a run in progress, mid-write
    rows = load_runs(tmp_path)[("T", "her")][0]
    assert [r["eval/success_rate"] for r in rows] == [0.1, 0.3]


def test_plot_metrics_only_methods_that_log_the_key(tmp_path):
    import pytest

    from torchrl_hcg.utils.plotting import plot_metrics

    her = [{"env_steps": 1000 * i, "eval/success_rate": 0.1 * i, "train/td_error": 0.5 / i} for i in (1, 2, 3)]
    hcg = [{**r, "hcg/entropy_p_he": 3.0 + 0.1 * i} for i, r in enumerate(her)]
    runs = {("T", "her"): [her, her], ("T", "hcg"): [hcg]}
    out = plot_metrics(runs, ["train/td_error", "hcg/entropy_p_he"], tmp_path / "m.png")
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match=r"hcg/entropy_p_ve.*logged keys: \[.*'hcg/entropy_p_he'"):
        plot_metrics(runs, ["hcg/entropy_p_ve"], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_panel_draws_only_methods_with_the_key():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_hcg.utils.plotting import _panel

    her = [{"env_steps": 1000, "eval/success_rate": 0.0}, {"env_steps": 2000, "eval/success_rate": 0.5}]
    hcg = [{**r, "hcg/x": 1.0 + i} for i, r in enumerate(her)]
    fig, ax = plt.subplots()
    drawn = _panel(ax, [("her", [her]), ("hcg", [hcg, hcg])], x="env_steps", y="hcg/x", max_x=None, title="",
                   ylabel="hcg/x", ylim=None)
    assert drawn == 1
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["hcg (2 seeds)"]
    assert ax.lines[0].get_ydata().tolist() == [1.0, 2.0]
    plt.close(fig)


@pytest.mark.slow
def test_plot_results_script_metrics_and_window(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    _write(tmp_path, "T", "her", 0, [0.0, 0.2])
    script = Path(__file__).resolve().parents[1] / "recipes" / "plot_results.py"
    base = [sys.executable, str(script), str(tmp_path), str(tmp_path / "f2.png"), "--budgets", "2000",
            "--wandb", "disabled"]
    ok = subprocess.run(base + ["--metrics", "eval/success_rate", "--window", "1000", "2000"],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "| T | her | 1/1 | 0.20 | 0.20 ± 0.00 |" in ok.stdout.splitlines()  # mean over (1k, 2k]
    assert (tmp_path / "f2_metrics.png").exists()
    bad = subprocess.run(base + ["--metrics", "hcg/entropy_p_he"], capture_output=True, text=True)
    assert bad.returncode != 0 and "hcg/entropy_p_he" in bad.stderr and "eval/success_rate" in bad.stderr
    _write(tmp_path, "T", "hcg", 0, [0.6, 0.8])
    reach = subprocess.run(base + ["--intervals", "2000", "--reach", "0.5"], capture_output=True, text=True)
    assert reach.returncode == 0, reach.stderr
    # hcg: 0.6 at 1k from (0, 0) -> 0.5 at 833 steps; her never (0.2 by 2k): hcg sooner for certain
    assert "| T | hcg | 1/1 | 833 [833, 833] (IQM [95% CI]) | 1.00 [1.00, 1.00] |" in reach.stdout.splitlines()
    no_budget = subprocess.run(base + ["--reach", "0.5"], capture_output=True, text=True)
    assert no_budget.returncode != 0 and "--reach needs --intervals" in no_budget.stderr


def test_load_runs_seed_filter(tmp_path):
    for seed, v in ((0, 0.1), (1, 0.2), (2, 0.3)):
        _write(tmp_path, "T", "her", seed, [v])
    assert [rows[0]["eval/success_rate"] for rows in load_runs(tmp_path, seeds=[0, 2])[("T", "her")]] == [0.1, 0.3]
    assert len(load_runs(tmp_path)[("T", "her")]) == 3


def test_runs_of_several_roots_are_pooled_and_a_run_in_two_is_refused(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    a, b = tmp_path / "finished", tmp_path / "partial"
    _write(a, "T", "her", 0, [0.0, 0.4])
    _write(a, "T", "hcg", 0, [0.1, 0.2])
    _write(b, "T", "hcg", 1, [0.3, 0.6])  # another seed of hcg
    _write(b, "T", "hcg,hcg.lower_bound=false", 0, [0.2, 0.8])
    runs = load_runs([a, b])
    assert sorted(runs) == [("T", "hcg"), ("T", "hcg,hcg.lower_bound=false"), ("T", "her")]
    xs, med, _, _ = curve_stats(runs[("T", "hcg")])  # seeds of both roots in one median
    assert xs.tolist() == [1000, 2000] and med.tolist() == [0.2, 0.4]
    script = Path(__file__).resolve().parents[1] / "recipes" / "plot_results.py"
    out = subprocess.run([sys.executable, str(script), str(a), str(b), str(tmp_path / "f.png"), "--budgets", "2000",
                          "--methods", "her", "hcg", "hcg,hcg.lower_bound=false", "--wandb", "disabled"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "| T | hcg | 2 | 0.40 ± 0.20 | 0.300 | 0.300 (to 2000) | – |" in out.stdout.splitlines()
    _write(b, "T", "her", 0, [0.0, 0.5])  # the same run under both roots
    with pytest.raises(ValueError, match=r"run T/her/seed0 is under two roots"):
        load_runs([a, b])
    out = subprocess.run([sys.executable, str(script), str(a), str(b), str(tmp_path / "f.png"), "--wandb", "disabled"],
                         capture_output=True, text=True)
    assert out.returncode != 0 and "is under two roots" in out.stderr
