"""The README's Python examples run as printed (the algebra and the curves), so that the
README stays true to the API."""

import os
import re

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _examples() -> list[str]:
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as f:
        text = f.read()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    # the sharding example needs a batch and a mesh of its reader's own
    return [b for b in blocks if "jax.sharding" not in b]


def test_readme_examples_run():
    examples = _examples()
    assert len(examples) >= 2, "the README's examples were not found"
    spaces = []
    for code in examples:
        spaces.append({})
        exec(compile(code, "README.md", "exec"), spaces[-1])
    # the curves example: the fitted curve's shapes and the energies its comment quotes
    (fit,) = [n for n in spaces if "curve" in n]
    qs = fit["qs"]
    assert fit["q"].shape == (301, 4) and fit["w"].shape == (301, 3)
    np.testing.assert_allclose(float(qs.energy(fit["curve"])), 34.16, atol=5e-3)
    squad = qs.squad(fit["times"], fit["keys"])
    np.testing.assert_allclose(float(qs.energy(squad)), 42.06, atol=5e-3)
    assert fit["grad"].shape == (5,) and np.all(np.isfinite(np.asarray(fit["grad"])))
