"""The zero-action control replays the evaluation episodes of a run."""
import json

import pytest

from torchrl_hcg.trainers import build_trainer
from torchrl_hcg.trainers.controls import write_zero_action_runs, zero_action_successes


@pytest.mark.slow
def test_zero_action_control_sees_the_runs_evaluation_episodes():
    # a run whose actor outputs zeros must score exactly what the control reports
    cfg = {"seed": 3, "env": {"name": "FetchPush-v4"}, "replay": {"kind": "her", "size": 5000},
           "model": {"hidden": [8]}, "trainer": {"epochs": 1, "test_episodes": 4}}
    trainer = build_trainer(cfg)
    for p in trainer.policy.parameters():
        p.data.zero_()
    run = [trainer.evaluate()["eval/success_rate"] for _ in range(3)]
    trainer.collector.shutdown()
    assert zero_action_successes("FetchPush-v4", seed=3, epochs=3, test_episodes=4) == run


def test_written_as_a_method_folder(tmp_path):
    (path,) = write_zero_action_runs(tmp_path, "PointMassGoal-v0", [1], epochs=2, steps_per_epoch=500, test_episodes=2)
    rows = [json.loads(x) for x in (path / "metrics.jsonl").read_text().splitlines()]
    assert path == tmp_path / "PointMassGoal-v0" / "zero_action" / "seed1"
    assert [r["env_steps"] for r in rows] == [500, 1000] and all(r["eval/success_rate"] == 0.0 for r in rows)
    with pytest.raises(ValueError, match="epochs and test_episodes"):
        zero_action_successes("PointMassGoal-v0", seed=0, epochs=0)
