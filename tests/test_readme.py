"""The README's composition example runs as written and visibly does HCG."""
import math
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"

pytestmark = pytest.mark.slow  # a few hundred HCG updates: ~30 s of CPU


@pytest.fixture(scope="module")
def composition(request):
    text = README.read_text()
    section = text.split("## Compose the pieces", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    return namespace


def test_composition_example_runs(composition):
    assert composition["index"].num_points > 0
    assert len(composition["history"]) == 8
    assert composition["rb"].sampler.curriculum.is_fitted


def test_composition_example_moves_curriculum_and_bound(composition):
    history = composition["history"]
    for key in ("hcg/entropy_p_he", "hcg/entropy_p_skewed"):
        values = [h[key] for h in history if key in h and math.isfinite(h[key])]
        assert len(values) >= 3, key
        assert max(values) - min(values) > 1e-3, f"{key} never moved: {values}"
    replaced = [h["replaced"] for h in history]
    assert max(replaced) > 0.0, "the bound never replaced a target"
    assert max(replaced) - min(replaced) > 1e-3, f"the bound-replaced share never moved: {replaced}"
