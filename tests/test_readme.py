"""The README's composition example runs as written."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_composition_example_runs(capsys):
    text = README.read_text()
    section = text.split("## Compose the pieces", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    out = capsys.readouterr().out
    assert "torch.Size([128, 2])" in out
    assert namespace["index"].num_points > 0
    assert namespace["batch"]["her_mask"].any()
