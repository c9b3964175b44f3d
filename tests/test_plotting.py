import json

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
