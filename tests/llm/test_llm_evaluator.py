import functools
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_openai import FakeOpenAI
from test_llm_prompt_parse import META, SCENE, highway_obs
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from gapl.actions import ACTION_INDEX
from gapl.config import ConfigError
from gapl.llm.cache import ResponseCache
from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator, LLMFailureRatioError
from gapl.llm.prompt import render_online_data

L, C, R, F, S = (ACTION_INDEX[n] for n in ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"))


def scene_data(rows, **scene):
    return render_online_data(highway_obs(rows), dict(SCENE, **scene), META, horizon=10)


@pytest.fixture
def rules(tmp_path):
    ev = LLMEffectEvaluator(LLMConfig(cache_path=str(tmp_path / "cache.sqlite")))
    yield ev
    ev.close()


def test_default_backend_ranks_blocked_lane_below_free_lane(rules):
    # a car right beside the ego in the left lane; the right lane is empty
    effects, valid = rules.evaluate([scene_data([(100, 4, 25, 0), (1, -4, 0, 0)])], 10)
    e = effects[0]
    assert valid.all()
    assert e[L, 1] > 0.5 > e[R, 1]  # crash probability
    assert e[R, 0] > e[L, 0]  # reward
    assert e[R, 1] < 0.05 and e[C, 1] < 0.05


def test_default_backend_close_leader_prefers_slowing_down(rules):
    # leader 20 m ahead, 3 m/s slower: keeping speed runs into it within the horizon, slowing down does not
    effects, _ = rules.evaluate([scene_data([(100, 4, 25, 0), (20, 0, -3, 0)], can_lane_left=False,
                                            can_lane_right=False)], 10)
    e = effects[0]
    assert e[S, 1] < 0.1 < 0.5 < e[C, 1] <= e[F, 1]
    assert e[S, 0] > e[C, 0] and e[S, 0] > e[F, 0]
    assert e[F, 2] > e[C, 2]  # accelerating costs energy
    # no lane on either side: lane changes act like IDLE
    np.testing.assert_allclose(e[L], e[C])
    np.testing.assert_allclose(e[R], e[C])


def test_default_backend_leader_at_same_speed_makes_accelerating_risky(rules):
    effects, _ = rules.evaluate([scene_data([(100, 4, 25, 0), (40, 0, 0, 0)])], 10)
    e = effects[0]
    assert e[F, 1] > 0.5 > 0.05 > e[C, 1]


def test_default_backend_free_road_rewards_speed(rules):
    effects, _ = rules.evaluate([scene_data([(100, 4, 22, 0)])], 10)
    e = effects[0]
    assert e[F, 0] > e[C, 0] > e[S, 0]
    assert (e[:, 1] < 0.01).all()


def test_cache_hits_and_concurrent_batch(rules):
    a, b = scene_data([(100, 4, 25, 0), (30, 0, -2, 0)]), scene_data([(100, 4, 25, 0), (40, 4, 1, 0)])
    rules.evaluate([a, b, a, b], 10)  # duplicates in one batch: one request each
    c = rules.counters
    assert (c.steps, c.calls, c.cache_misses, c.cache_hits) == (4, 2, 2, 0)
    rules.evaluate([a, b], 10)
    assert (c.calls, c.cache_hits) == (2, 2)
    assert c.as_dict()["calls_per_step"] == pytest.approx(2 / 6)


def test_cache_shared_across_processes(tmp_path):
    path = tmp_path / "shared.sqlite"
    code = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator, LLMFailureRatioError
        from test_llm_prompt_parse import highway_obs, SCENE, META
        from gapl.llm.prompt import render_online_data
        d = render_online_data(highway_obs([(100, 4, 25, 0), (20, 0, -5, 0)]), SCENE, META, 10)
        ev = LLMEffectEvaluator(LLMConfig(cache_path={str(path)!r}))
        e, v = ev.evaluate([d], 10)
        print(json.dumps({{"calls": ev.counters.calls, "hits": ev.counters.cache_hits, "e": e.tolist()}}))
    """)
    runs = []
    for _ in range(2):
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    assert (runs[0]["calls"], runs[0]["hits"]) == (1, 0)
    assert (runs[1]["calls"], runs[1]["hits"]) == (0, 1)
    assert runs[0]["e"] == runs[1]["e"]


def test_corrupted_cache_is_rebuilt(tmp_path):
    path = tmp_path / "c.sqlite"
    path.write_bytes(b"this is not a database" * 100)
    cache = ResponseCache(path)
    assert cache.rebuilt and len(cache) == 0
    cache.put("k", "m", {"texts": ["x"]})
    assert cache.get("k") == {"texts": ["x"]}
    assert list(tmp_path.glob("c.sqlite.corrupt-*"))


@pytest.fixture
def fake_key(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-FAKE-KEY-123")
    return "sk-test-FAKE-KEY-123"


@pytest.mark.parametrize("script,requests,valid", [
    (["ok"], 1, True),
    (["500", "ok"], 2, True),
    (["429", "ok"], 2, True),
    (["sleep:2.5", "ok"], 2, True),
    (["truncate", "ok"], 2, True),
    (["400"], 1, False),  # not retryable: marked fallback
    (["500"] * 3, 3, False),  # retries exhausted (num_retries = 2)
])
def test_litellm_round_trip_against_local_server(fake_key, tmp_path, script, requests, valid):
    d = scene_data([(100, 4, 25, 0), (20, 0, -5, 0)])
    with FakeOpenAI(script) as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, timeout=1.0,
                                          num_retries=2, backoff=0.01, cache_path=str(tmp_path / "c.sqlite")))
        effects, ok = ev.evaluate([d], 10)
        ev.close()
        assert len(srv.requests) == requests and ev.counters.calls == requests
        assert ok[0] == valid
        assert srv.requests[0]["n"] == 3 and srv.requests[0]["temperature"] == 0.7
        assert {k.lower(): v for k, v in srv.headers[0].items()}["authorization"] == f"Bearer {fake_key}"
    if valid:
        ref, _ = LLMEffectEvaluator(LLMConfig(cache_path=None)).evaluate([d], 10)
        np.testing.assert_allclose(effects, ref, rtol=1e-5)
    else:
        assert (effects == 0).all() and ev.counters.fallbacks == 1
    assert fake_key.encode() not in (tmp_path / "c.sqlite").read_bytes()


def test_invalid_answers_are_retried_then_marked(fake_key):
    d = scene_data([(100, 4, 25, 0)])
    with FakeOpenAI(["text:I cannot answer that", "ok"]) as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          parse_retries=1, backoff=0.01))
        _, ok = ev.evaluate([d], 10)
        assert ok.all() and ev.counters.parse_failures == 3 and len(srv.requests) == 2
    with FakeOpenAI(default="text:[]") as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          parse_retries=1, backoff=0.01))
        eff, ok = ev.evaluate([d], 10)
        assert not ok.any() and ev.counters.fallbacks == 1 and (eff == 0).all()


@pytest.mark.parametrize("kwargs,match", [
    (dict(model="gpt-4"), "model='gpt-4' must be a litellm model string"),
    (dict(temperature=3.0), r"temperature=3.0.*\[0.0, 2.0\]"),
    (dict(n_samples=0), "n_samples=0"),
    (dict(response_format="xml"), r"response_format='xml'.*\['auto', 'json_object', 'none'\]"),
    (dict(extra={"api_key": "sk-x"}), "API keys are read from the environment"),
    (dict(max_failure_ratio=1.5), r"max_failure_ratio=1.5.*\[0.0, 1.0\]"),
    (dict(max_failure_ratio="half"), r"max_failure_ratio='half' must be a number"),
    (dict(failure_window=0), r"failure_window=0.*\[1, 100000\]"),
    (dict(api_base="http://user:sk-x@127.0.0.1:8000/v1"), "api_base must not carry credentials"),
    (dict(api_base="https://example.test/v1?key=sk-x"), "api_base must not carry credentials"),
    (dict(api_base="127.0.0.1:8000"), r"api_base='127.0.0.1:8000' must be an http\(s\) URL or null"),
    (dict(max_failures=3), r"llm: unknown key\(s\) \['max_failures'\]; allowed keys: \[.*'max_failure_ratio'"),
])
def test_bad_llm_config(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        LLMConfig(**kwargs)


def _llm_env(cache):
    from gapl.envs import make_env
    from gapl.transforms import LLMEffectTransform

    return TransformedEnv(make_env("highway", vehicles_count=5),
                          LLMEffectTransform("highway", LLMConfig(cache_path=cache), top_n=2))


def test_transform_specs_and_collector(tmp_path):
    from torchrl.collectors import Collector

    from gapl.transforms import LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY, LLM_VALID_KEY

    env = _llm_env(str(tmp_path / "c.sqlite"))
    check_env_specs(env)
    td = env.reset()
    assert td[LLM_EFFECTS_KEY].shape == (5, 4) and td[LLM_VALID_KEY].item()
    assert td[LLM_CANDIDATES_KEY].sum() == 2
    best = td[LLM_EFFECTS_KEY][:, 0].argsort(descending=True)[:2]
    assert td[LLM_CANDIDATES_KEY][best].all()
    collector = Collector(functools.partial(_llm_env, str(tmp_path / "c.sqlite")), policy=None, frames_per_batch=6,
                          total_frames=12, auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch["next", *LLM_EFFECTS_KEY].shape == (6, 5, 4)
    assert batch["next", *LLM_VALID_KEY].all()
    assert torch.isfinite(batch["next", *LLM_EFFECTS_KEY]).all()


def test_transform_batched_under_parallel_env(tmp_path):
    from torchrl.envs import ParallelEnv

    from gapl.envs import make_env
    from gapl.transforms import LLM_EFFECTS_KEY, LLMEffectTransform

    penv = TransformedEnv(ParallelEnv(2, functools.partial(make_env, "merge", vehicles_count=5), use_buffers=False),
                          LLMEffectTransform("merge", LLMConfig(cache_path=str(tmp_path / "c.sqlite"))))
    try:
        td = penv.rollout(3, break_when_any_done=False)
    finally:
        penv.close()
    assert td["next", *LLM_EFFECTS_KEY].shape == (2, 3, 5, 4)
    assert penv.transform.counters.steps == 2 * 4  # reset + 3 steps, 2 envs


def test_batch_of_four_waits_for_one_round_trip(fake_key):
    import time

    datas = [scene_data([(100, 4, 25, 0), (10.0 * (i + 2), 0, -1, 0)]) for i in range(4)]
    with FakeOpenAI(default="sleep:0.6") as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          concurrency=4, timeout=5.0))
        ev.evaluate(datas[:1], 10)  # warm up litellm's client
        t = time.perf_counter()
        _, ok = ev.evaluate(datas, 10)
        elapsed = time.perf_counter() - t
    assert ok.all() and len(srv.requests) == 5
    assert elapsed < 1.5, f"4 concurrent requests of 0.6 s took {elapsed:.2f} s"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed on exit: nothing listens there


def test_connection_refused_is_retried_then_marked(fake_key, tmp_path):
    d = scene_data([(100, 4, 25, 0), (20, 0, -5, 0)])
    ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=f"http://127.0.0.1:{_free_port()}/v1",
                                      timeout=2.0, num_retries=2, backoff=0.01, cache_path=str(tmp_path / "c.sqlite")))
    effects, ok = ev.evaluate([d], 10)
    ev.close()
    c = ev.counters
    assert not ok[0] and (effects == 0).all()
    assert (c.calls, c.transport_errors, c.fallbacks) == (3, 3, 1)  # 1 try + 2 retries, then the marked fallback
    assert len(ResponseCache(tmp_path / "c.sqlite")) == 0  # a failure is never cached


def _distinct_states(n):
    return [scene_data([(100, 4, 25, 0), (12.0 + 3 * i, 0, -1, 0)]) for i in range(n)]


def test_failure_ratio_below_limit_keeps_going_and_counts(fake_key, caplog):
    # every third request fails (no transport retries): 1/3 of the states fall back, limit 0.5
    import logging

    caplog.set_level(logging.INFO, logger="gapl.llm")
    with FakeOpenAI(cycle=["ok", "ok", "500"]) as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          num_retries=0, concurrency=1, max_failure_ratio=0.5, failure_window=6))
        valid = [bool(ev.evaluate([d], 10)[1][0]) for d in _distinct_states(12)]
        ev.close()
    assert valid == [True, True, False] * 4
    assert ev.counters.fallbacks == 4 and ev.counters.transport_errors == 4
    # every fallback is logged, as a warning on a 1-2-5 schedule
    logged = [(r.levelname, r.getMessage().split(":")[0]) for r in caplog.records if "LLM fallback #" in r.getMessage()]
    assert logged == [("WARNING", "LLM fallback #1"), ("WARNING", "LLM fallback #2"), ("INFO", "LLM fallback #3"),
                      ("INFO", "LLM fallback #4")]


def test_failure_ratio_above_limit_stops_with_clear_error(fake_key):
    states = _distinct_states(6)
    with FakeOpenAI(default="500") as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          num_retries=0, max_failure_ratio=0.5, failure_window=4))
        for d in states[:3]:  # the window is not full yet: marked fallbacks, training goes on
            assert not ev.evaluate([d], 10)[1][0]
        with pytest.raises(LLMFailureRatioError, match=r"llm.max_failure_ratio: 4 of the last 4 LLM evaluations fell "
                                                       r"back \(ratio 1.00 > max_failure_ratio=0.5; allowed values"):
            ev.evaluate([states[3]], 10)
        ev.close()
    assert ev.counters.fallbacks == 4
    # 1.0 disables the check
    with FakeOpenAI(default="500") as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          num_retries=0, max_failure_ratio=1.0, failure_window=2))
        _, ok = ev.evaluate(states, 10)
        ev.close()
    assert not ok.any() and ev.counters.fallbacks == 6


def test_default_offline_backend_never_trips_the_failure_ratio(rules):
    _, ok = rules.evaluate(_distinct_states(8), 10)
    assert ok.all() and rules.counters.fallbacks == 0
    assert rules.config.max_failure_ratio == 0.5 and rules.config.failure_window == 50
