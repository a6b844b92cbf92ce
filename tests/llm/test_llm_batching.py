"""Batched LLM requests (one litellm call per batch of states, gapl.llm.backends.BATCH_PROMPTS_PARAM):
the same effects, cache rows and counters as one call per state."""

import dataclasses
import hashlib
import json

import numpy as np
import pytest
from test_llm_evaluator import scene_data

import gapl.llm.evaluator as evaluator_module
from gapl.llm.backends import BATCH_PROMPTS_PARAM, _rule_based_answer, answers_batches, register_backends
from gapl.llm.cache import ResponseCache
from gapl.llm.evaluator import LLMBudgetExceeded, LLMConfig, LLMEffectEvaluator

# a batch with a repeated state: 7 distinct prompts out of 8 states
STATES = [
    [(0.0, 0.0, 0.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (25.0, 0.0, -3.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (12.0, 4.0, 0.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (30.0, -4.0, 2.0, 0.0), (-20.0, 0.0, 4.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (8.0, 0.0, -6.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (25.0, 0.0, -3.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (40.0, 4.0, 1.0, 0.0), (15.0, -4.0, -1.0, 0.0)],
    [(0.0, 0.0, 0.0, 0.0), (18.0, 0.0, -2.0, 0.0)],
]
EXACT = [f.name for f in dataclasses.fields(evaluator_module.LLMCounters) if f.name != "latency_s"]


def datas(speeds=(25.0,)):
    return [scene_data(rows, speed=s) for s in speeds for rows in STATES]


def counters(ev):
    return {k: getattr(ev.counters, k) for k in EXACT}


@pytest.fixture
def spy(monkeypatch):
    """Every litellm call the evaluators send, as the number of prompts it carries."""
    calls = []
    real = evaluator_module._completion

    def counting(litellm, kwargs, timeout):
        calls.append(len(kwargs.get(BATCH_PROMPTS_PARAM, [None])))
        return real(litellm, kwargs, timeout)

    monkeypatch.setattr(evaluator_module, "_completion", counting)
    return calls


def make(tmp_path, name, batch, **cfg):
    ev = LLMEffectEvaluator(LLMConfig(cache_path=str(tmp_path / f"{name}.sqlite") if name else None, **cfg))
    assert ev.batch_requests  # the offline backends answer batches
    ev.batch_requests = batch
    return ev


def test_rule_backend_answers_batches():
    import litellm

    register_backends()
    assert answers_batches(litellm, "gapl-rules")
    assert not answers_batches(litellm, "openai")


@pytest.mark.parametrize("model", ["gapl-rules/v1", "gapl-rules/v2"])
def test_rule_models_are_priced_at_zero_without_a_lookup_fallback(model, monkeypatch):
    """litellm knows the rule models at zero per token, and an answer carries its cost (0.0), so litellm's
    cost calculator reads it instead of pricing the call (the fallback search ran on every call)."""
    import litellm
    import litellm.cost_calculator as cost_calculator

    register_backends()
    info = litellm.get_model_info(model)
    assert (info["input_cost_per_token"], info["output_cost_per_token"], info["litellm_provider"]) == (
        0.0, 0.0, "gapl-rules")
    priced = []
    real = cost_calculator.completion_cost
    monkeypatch.setattr(cost_calculator, "completion_cost", lambda *a, **k: priced.append(1) or real(*a, **k))
    resp = litellm.completion(model=model, messages=[{"role": "user", "content": "no online data here"}])
    assert resp._hidden_params["response_cost"] == 0.0
    assert priced == []  # the stamped cost was used
    assert litellm.completion_cost(completion_response=resp) == 0.0
    assert resp.usage.prompt_tokens > 0  # token counts are still reported


def test_one_call_per_batch_same_effects_counters_and_cache(tmp_path, spy):
    per_state, batched = make(tmp_path, "a", False), make(tmp_path, "b", True)
    d = datas()
    calls, out = {}, {}
    for npass in range(2):  # the second pass is answered from the cache
        for name, ev in (("per_state", per_state), ("batched", batched)):
            spy.clear()
            out[name, npass] = ev.evaluate(d, 10)
            calls[name, npass] = list(spy)
    e1, v1 = out["per_state", 0]
    for key in out:
        np.testing.assert_array_equal(out[key][0], e1)  # bit-identical
        np.testing.assert_array_equal(out[key][1], v1)
    assert v1.all()
    assert counters(per_state) == counters(batched)
    c = batched.counters
    assert (c.steps, c.calls, c.cache_misses, c.cache_hits, c.fallbacks, c.parse_failures) == (16, 7, 7, 7, 0, 0)
    assert c.prompt_tokens > 0 and c.completion_tokens > 0
    # one call per distinct state vs one call carrying the 7 distinct prompts; then all hits
    assert calls["per_state", 0] == [1] * 7 and calls["batched", 0] == [7]
    assert calls["per_state", 1] == calls["batched", 1] == []
    rows = {}
    for name in ("a", "b"):
        cache = ResponseCache(tmp_path / f"{name}.sqlite")
        rows[name] = sorted(cache.conn.execute("SELECT key, model, value FROM responses").fetchall())
        cache.close()
    assert rows["a"] == rows["b"] and len(rows["a"]) == 7
    # a cache written one call per state answers the batched evaluator (same keys)
    reader = make(tmp_path, "a", True)
    np.testing.assert_array_equal(reader.evaluate(d, 10)[0], e1)
    assert (reader.counters.cache_hits, reader.counters.calls) == (7, 0)
    for ev in (per_state, batched, reader):
        ev.close()


_FLAKY = None


def flaky_provider():
    """``gapl-flaky``: a batched in-process backend whose answer to a prompt depends only on the prompt
    and on how often it was asked: every third prompt (by hash) is invalid the first time it is asked,
    every fifth always; the others get the rule-based answer."""
    global _FLAKY
    import litellm

    if _FLAKY is None:
        from litellm import CustomLLM
        from litellm.types.utils import Choices, Message, Usage

        class Flaky(CustomLLM):
            answers_batches = True

            def __init__(self):
                super().__init__()
                self.asked: dict[str, int] = {}

            def answer(self, prompt):
                h = int(hashlib.sha256(prompt.encode()).hexdigest(), 16)
                k = self.asked[prompt] = self.asked.get(prompt, 0) + 1
                if h % 5 == 0 or (h % 3 == 0 and k == 1):
                    return "no table here"
                return _rule_based_answer(prompt)

            def completion(self, model, messages, api_base, custom_prompt_dict, model_response, print_verbose,
                           encoding, api_key, logging_obj, optional_params, *args, **kwargs):
                prompts = optional_params.get(BATCH_PROMPTS_PARAM) or [messages[-1]["content"]]
                n = int(optional_params.get("n", 1) or 1)
                choices, tokens = [], 0
                for k, prompt in enumerate(prompts):
                    text = self.answer(prompt)
                    choices += [Choices(index=k * n + i, message=Message(role="assistant", content=text),
                                        finish_reason="stop") for i in range(n)]
                    tokens += len(text)
                model_response.choices = choices
                model_response.usage = Usage(prompt_tokens=len(prompts), completion_tokens=tokens,
                                             total_tokens=len(prompts) + tokens)
                return model_response

        register_backends()
        _FLAKY = Flaky()
        litellm.custom_provider_map = [p for p in litellm.custom_provider_map if p["provider"] != "gapl-flaky"] + [
            {"provider": "gapl-flaky", "custom_handler": _FLAKY}]
    _FLAKY.asked.clear()
    return _FLAKY


def test_parse_failures_retries_and_fallbacks_counted_as_one_call_per_state(tmp_path, spy):
    d = datas(speeds=(20.0, 25.0, 30.0))
    prompts = {evaluator_module.build_prompt(x, 10, json_object=False) for x in d}
    hashes = [int(hashlib.sha256(p.encode()).hexdigest(), 16) for p in prompts]
    assert any(h % 5 == 0 for h in hashes) and any(h % 3 == 0 and h % 5 for h in hashes)  # both kinds occur
    results = {}
    for batch in (False, True):
        flaky_provider()
        ev = make(tmp_path, f"f{batch}", batch, model="gapl-flaky/v1", response_format="none",
                  parse_retries=1, n_samples=1)
        spy.clear()
        effects, valid = ev.evaluate(d, 10)
        results[batch] = (effects, valid, counters(ev), list(spy))
        ev.close()
    (e1, v1, c1, spy1), (e2, v2, c2, spy2) = results[False], results[True]
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(v1, v2)
    assert c1 == c2
    always_bad = sum(h % 5 == 0 for h in hashes)
    once_bad = sum(h % 3 == 0 and h % 5 != 0 for h in hashes)
    assert c2["fallbacks"] == always_bad
    assert c2["parse_failures"] == 2 * always_bad + once_bad
    assert c2["calls"] == len(prompts) + always_bad + once_bad  # one retry round for the invalid ones
    bad = {p for p, h in zip(prompts, hashes) if h % 5 == 0}
    assert (~v2).sum() == sum(evaluator_module.build_prompt(x, 10, json_object=False) in bad for x in d)
    assert spy1 == [1] * c1["calls"]
    assert spy2 == [len(prompts), always_bad + once_bad]  # one batched call per round


@pytest.mark.parametrize("on_budget", ["fallback", "stop"])
def test_budget_cap_counts_each_prompt_of_a_batched_call(tmp_path, spy, on_budget):
    d = datas()
    cap = 4
    for batch in (False, True):
        ev = make(tmp_path, f"b{batch}{on_budget}", batch, max_calls=cap, on_budget=on_budget)
        spy.clear()
        if on_budget == "stop":
            with pytest.raises(LLMBudgetExceeded, match="llm.max_calls=4"):
                ev.evaluate(d, 10)
        else:
            _, valid = ev.evaluate(d, 10)
            # 4 distinct prompts answered (batched: the first 4, one of them repeated in the batch)
            assert valid.sum() == cap + 1 if batch else valid.sum() in (cap, cap + 1)
        ev._pool.shutdown(wait=True)  # the per-state calls still in flight when the cap stopped the batch
        assert ev.counters.calls == ev.budget.calls == cap
        assert ev.counters.budget_fallbacks == (7 - cap if on_budget == "fallback" else 0)
        assert ev.counters.fallbacks == 0
        assert len(ev.cache) == cap  # the answered prompts are cached, also when the cap stops the run
        if batch:
            assert spy == [cap]  # the refused prompts are not sent
        ev.close()


def test_transport_error_of_a_batched_call_is_retried_and_counted_per_prompt(tmp_path, spy, monkeypatch):
    d = datas()
    results, real = {}, evaluator_module._completion
    for batch in (False, True):
        ev = make(tmp_path, None, batch, backoff=0.0, num_retries=2)
        failed = []

        def first_try_fails(litellm, kwargs, timeout, real=real, failed=failed):
            prompts = tuple(kwargs.get(BATCH_PROMPTS_PARAM) or [kwargs["messages"][-1]["content"]])
            if prompts not in failed:
                failed.append(prompts)
                raise ConnectionError("connection reset")
            return real(litellm, kwargs, timeout)

        monkeypatch.setattr(evaluator_module, "_completion", first_try_fails)
        effects, valid = ev.evaluate(d, 10)
        results[batch] = effects, valid, counters(ev)
        ev.close()
    (e1, _, c1), (e2, v2, c2) = results[False], results[True]
    np.testing.assert_array_equal(e1, e2)
    assert v2.all() and c1 == c2
    assert (c2["transport_errors"], c2["calls"], c2["fallbacks"]) == (7, 14, 0)


def test_transform_batched_rows_and_effects(tmp_path):
    """The LLM stage over a batch of states: the batched evaluator writes the same tensors."""
    import torch
    from tensordict import TensorDict
    from test_llm_prompt_parse import SCENE, highway_obs

    from gapl.llm.transform import LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY, LLM_VALID_KEY, LLMEffectTransform

    obs = torch.as_tensor(np.stack([highway_obs(rows) for rows in STATES]), dtype=torch.float32)
    td = TensorDict({"observation": obs, **{k: torch.as_tensor(np.stack([np.asarray(SCENE[k])] * len(STATES)))
                                            for k in SCENE}}, [len(STATES)])
    out = {}
    for batch in (False, True):
        t = LLMEffectTransform("highway", LLMConfig(cache_path=str(tmp_path / f"t{batch}.sqlite")))
        t.evaluator.batch_requests = batch
        r = t._evaluate(td.clone())
        out[batch] = [r.get(k) for k in (LLM_EFFECTS_KEY, LLM_VALID_KEY, LLM_CANDIDATES_KEY)], counters(t.evaluator)
        t.evaluator.close()
    for a, b in zip(out[False][0], out[True][0]):
        assert torch.equal(a, b)
    assert out[False][1] == out[True][1]
    assert json.dumps(out[True][1])
