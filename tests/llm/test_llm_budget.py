"""LLM budgets (llm.max_calls, llm.max_cost_usd, llm.on_budget): gapl.llm.evaluator.LLMBudget."""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch
from fake_openai import FakeOpenAI
from test_llm_evaluator import scene_data

from gapl.config import ConfigError
from gapl.llm.evaluator import LLMBudget, LLMBudgetExceeded, LLMConfig, LLMEffectEvaluator

ROOT = Path(__file__).resolve().parents[2]


def states(n):
    """``n`` distinct states (distinct prompts: no request is shared)."""
    return [scene_data([(100, 4, 20 + i, 0), (30 + i, 0, -2, 0)]) for i in range(n)]


@pytest.fixture
def fake_key(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-not-a-real-key")


def hosted(srv, **kw):
    return LLMConfig(model=kw.pop("model", "openai/fake-model"), api_base=srv.api_base, timeout=5.0, num_retries=0,
                     n_samples=1, concurrency=1, cache_path=None, **kw)


def test_call_cap_stops_after_exactly_that_many_calls(fake_key):
    with FakeOpenAI() as srv:
        ev = LLMEffectEvaluator(hosted(srv, max_calls=3))
        for d in states(3):  # three calls fit
            assert ev.evaluate([d], 10)[1].all()
        with pytest.raises(LLMBudgetExceeded, match=r"llm\.max_calls=3 reached \(3 LLM calls") as info:
            ev.evaluate(states(4)[3:], 10)
        ev.close()
        assert len(srv.requests) == 3  # the refused call was never sent
    assert info.value.field == "llm.max_calls" and isinstance(info.value, ConfigError)


def test_cost_cap_with_litellm_price_of_a_known_model_triggers_at_the_expected_call(fake_key):
    import litellm

    price = litellm.model_cost["gpt-4o-mini"]
    per_call = 100 * price["input_cost_per_token"] + 50 * price["output_cost_per_token"]  # the fake's usage
    with FakeOpenAI() as srv:
        ev = LLMEffectEvaluator(hosted(srv, model="openai/gpt-4o-mini", max_cost_usd=2.5 * per_call))
        with pytest.raises(LLMBudgetExceeded, match=r"llm\.max_cost_usd=") as info:
            for d in states(10):
                ev.evaluate([d], 10)
        ev.close()
        # calls 1-3 are sent (spent 0, 1x, 2x < 2.5x before each); the 4th is refused (3x >= 2.5x)
        assert len(srv.requests) == 3
    assert info.value.calls == 3
    assert ev.counters.cost_usd == pytest.approx(3 * per_call)
    assert ev.counters.as_dict()["cost_usd_per_step"] == pytest.approx(3 * per_call / 4)


def test_fallback_mode_goes_on_counts_and_is_not_a_failure(fake_key):
    with FakeOpenAI() as srv:
        ev = LLMEffectEvaluator(hosted(srv, max_calls=2, on_budget="fallback", failure_window=2))
        effects, valid = ev.evaluate(states(6), 10)
        ev.close()
        assert len(srv.requests) == 2
    assert valid.sum() == 2 and (effects[~valid] == 0).all()
    c = ev.counters.as_dict()
    assert c["budget_fallbacks"] == 4 and c["calls"] == 2  # the failure-ratio check did not fire


def test_offline_backend_costs_nothing_and_a_shared_budget_spans_evaluators(tmp_path):
    budget = LLMBudget(max_calls=3, max_cost_usd=0.0 + 1e-9)
    cfg = LLMConfig(n_samples=1, cache_path=None, max_calls=3)
    a = LLMEffectEvaluator(cfg, budget=budget)
    b = LLMEffectEvaluator(cfg, budget=budget)
    a.evaluate(states(2), 10)
    b.evaluate(states(3)[2:], 10)  # the 3rd call of the shared budget
    assert budget.state() == {"calls": 3, "cost_usd": 0.0}
    with pytest.raises(LLMBudgetExceeded, match="llm.max_calls=3"):
        b.evaluate(states(4)[3:], 10)
    # a resumed run starts from what the checkpoint recorded
    assert LLMBudget.from_config(cfg, spent_calls=3).exceeded().field == "llm.max_calls"
    a.close()
    b.close()


@pytest.mark.parametrize("kw,match", [({"max_calls": -1}, "max_calls=-1"), ({"max_cost_usd": -0.5}, "max_cost_usd"),
                                      ({"on_budget": "pause"}, "on_budget='pause'")])
def test_bad_budget_values_name_the_field(kw, match):
    with pytest.raises(ConfigError, match=match):
        LLMConfig(**kw)


@pytest.mark.parametrize("collector", ["collector.kind=single", "collector.kind=multi_sync"])
def test_main_job_stops_at_the_call_cap_with_a_resumable_checkpoint(tmp_path, fake_key, collector):
    """The budget lives in the main process: ``single`` evaluates every state there, ``multi_sync`` (with
    ``collector.effects=auto``, i.e. ``batch``) each collected batch's states."""
    from test_gapl_ppo import tiny

    cap = 40
    with FakeOpenAI() as srv:
        args = tiny(tmp_path, "preset=wo_sim", "ppo.total_frames=256", "checkpoint_every=100", "eval.episodes=0",
                    "llm.model=openai/fake-model", f"llm.api_base={srv.api_base}", "llm.n_samples=1",
                    "llm.num_retries=0", f"llm.max_calls={cap}", collector)
        res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600, env=dict(os.environ))
        n_requests = len(srv.requests)
    assert res.returncode == 2, res.stderr[-3000:]
    assert "llm.max_calls=40 reached" in res.stderr and "resume=true" in res.stderr
    assert n_requests == cap + 1  # the provider check's one request, then exactly the cap
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["llm_budget"]["calls"] == cap
    assert 0 < state["frames"] < 256 and state["frames"] % 32 == 0  # the last finished batch
    # resume with fallback: finishes the run, no further call is sent, the fallbacks are counted
    with FakeOpenAI() as srv:
        args = [a for a in args if not a.startswith("llm.api_base=")] + [f"llm.api_base={srv.api_base}",
                                                                          "llm.on_budget=fallback", "resume=true"]
        res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600, env=dict(os.environ))
        assert len(srv.requests) == 1  # the provider check only
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 256 and summary["llm_train"]["budget_fallbacks"] > 0
    assert summary["llm_budget"]["calls"] == cap and summary["llm_train"]["calls"] == 0
    # the logger's CSV record has the documented names (gapl.loggers.PPO_METRICS)
    from gapl.loggers import PPO_METRICS

    logged = {p.stem for p in (tmp_path / "run" / "logs" / "train" / "scalars").glob("*.csv")}
    assert {"frames", "loss_ppo", "llm_calls_per_step", "llm_cost_usd", "llm_budget_fallbacks"} <= logged
    assert logged <= set(PPO_METRICS)
