"""The real local LLM (local/smollm2). Runs only where the optional extra is installed."""

import pytest

from gapl.llm.local import local_llm_available

AVAILABLE, WHY = local_llm_available("smollm2")
pytestmark = pytest.mark.skipif(not AVAILABLE, reason=f"local LLM not installed: {WHY}")


def test_local_smollm2_answers_valid_json_through_litellm(tmp_path):
    from test_llm_evaluator import scene_data

    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    ev = LLMEffectEvaluator(LLMConfig(model="local/smollm2", n_samples=1, cache_path=str(tmp_path / "c.sqlite"),
                                      max_tokens=400))
    effects, valid = ev.evaluate([scene_data([(100, 4, 25, 0), (1, -4, 0, 0)])], 10)
    c = ev.counters
    assert c.calls >= 1 and c.completion_tokens > 0
    # constrained decoding yields parseable JSON; values may still be rejected (e.g. Crash > 1)
    assert valid.all() or c.parse_failures > 0
    assert effects.shape == (1, 5, 4)
    ev.evaluate([scene_data([(100, 4, 25, 0), (1, -4, 0, 0)])], 10)
    assert c.cache_hits == (1 if valid.all() else 0)
