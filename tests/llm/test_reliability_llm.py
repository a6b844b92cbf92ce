"""Reliability of the LLM stage against hostile inputs and broken providers (issue 13, LLM items).

Real components only: real sqlite files (damaged byte by byte), real subprocesses opening one
cache at the same moment, a real HTTP server on 127.0.0.1 (``fake_openai.FakeOpenAI``) that drips
its answer or answers with hostile JSON, and the recipes as a user runs them.

Every test that injects faults adds them to ``fault_counts.FAULTS`` (class -> [injected, survived, data lost]);
with ``GAPL_FAULT_REPORT=<file>`` the totals are added to that JSON file (as tests/test_reliability.py does).
"""

from __future__ import annotations

import json
import logging
import os
import re
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fake_openai import FakeOpenAI
from fault_counts import count

from gapl.config import ConfigError
from gapl.evaluation import evaluate

ROOT = Path(__file__).resolve().parents[2]
KEY = "sk-test-RELIABILITY-LLM-0123456789"
@pytest.fixture
def fake_key(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    return KEY


def compose(recipe: str, *overrides: str) -> dict:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = hydra_compose(recipe, overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def state(i: int = 0):
    from test_llm_prompt_parse import META, SCENE, highway_obs

    from gapl.llm.prompt import render_online_data

    return render_online_data(highway_obs([(100, 4, 25, 0), (12.0 + 3 * i, 0, -1, 0)]), SCENE, META, horizon=10)


VALID = json.dumps([{"Action": a, "Reward": 1.0, "Crash": 0.1, "Energy": 0.2, "Comfort": -0.1, "Explanation": "x"}
                    for a in ("IDLE", "Turn-Left", "Turn-Right", "Acceleration", "Deceleration")])


def tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# =============================================================== 1. llm.cache_path that is not a cache file
def _directory(tmp_path):
    d = tmp_path / "cache.sqlite"
    (d / "notes").mkdir(parents=True)
    (d / "notes" / "mine.txt").write_text("a user's file")
    (d / "data.bin").write_bytes(os.urandom(100))
    return d, r"is a directory, not a cache file"


def _under_a_file(tmp_path):
    (tmp_path / "plain").write_text("a user's file")
    return tmp_path / "plain" / "cache.sqlite", r"cannot create its folder"


def _foreign_database(tmp_path):
    path = tmp_path / "app.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE users (name TEXT)")
    conn.execute("INSERT INTO users VALUES ('ada')")
    conn.commit()
    conn.close()
    return path, r"is a sqlite database but not a gapl LLM cache \(tables \['users'\]\)"


@pytest.mark.parametrize("make", [_directory, _under_a_file, _foreign_database])
def test_cache_path_that_is_not_a_cache_is_refused_and_left_alone(tmp_path, make):
    from gapl.llm.cache import ResponseCache
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator, check_provider

    path, why = make(tmp_path)
    before = tree(tmp_path)
    for open_it in (lambda: ResponseCache(path), lambda: LLMEffectEvaluator(LLMConfig(cache_path=str(path))),
                    lambda: check_provider(LLMConfig(cache_path=str(path)))):
        with pytest.raises(ConfigError, match=rf"llm.cache_path='{re.escape(str(path))}': {why}.* or to null for no "
                                              r"cache"):
            open_it()
    assert tree(tmp_path) == before  # nothing renamed, created or changed
    assert not list(tmp_path.rglob("*corrupt*"))
    count("LLM cache: llm.cache_path not a cache file (directory, under a file, another program's database)", 3, 3)


def test_gapl_ppo_with_a_directory_as_cache_path_stops_before_any_work(tmp_path):
    cache, _ = _directory(tmp_path)
    before = tree(cache)
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=merge",
                          f"out={tmp_path / 'run'}", f"warmup.out={tmp_path / 'wu'}", f"grounder.out={tmp_path / 'g'}",
                          f"llm.cache_path={cache}", "progress=false"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr[-3000:]
    assert f"error: llm.cache_path='{cache}': is a directory, not a cache file" in res.stderr
    assert "Traceback" not in res.stderr
    assert tree(cache) == before and not list(tmp_path.glob("*corrupt*"))
    assert not (tmp_path / "wu").exists() and not (tmp_path / "g").exists()
    count("LLM cache: llm.cache_path a directory (recipes/gapl_ppo.py)", 1, 1)


_OPENER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    from gapl.llm.cache import ResponseCache
    path, go, wid = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    while not go.exists():
        pass  # all openers start at the same moment
    cache = ResponseCache(path)
    cache.put(f"k{wid}", "m", {"texts": [wid]})
    print(json.dumps({"rebuilt": cache.rebuilt, "got": cache.get(f"k{wid}")}))
""")


def test_fresh_cache_opened_by_six_processes_at_once_is_never_renamed(tmp_path):
    """6 real processes open a cache that does not exist yet at the same moment, 5 times."""
    from gapl.llm.cache import ResponseCache

    trials, procs_per_trial = 5, 6
    for trial in range(trials):
        d = tmp_path / f"t{trial}"
        d.mkdir()
        path, go = d / "sub" / "cache.sqlite", d / "go"
        procs = [subprocess.Popen([sys.executable, "-c", _OPENER, str(path), str(go), str(w)], cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for w in range(procs_per_trial)]
        time.sleep(1.5)  # let them import and spin on the go file
        go.touch()
        outs = [p.communicate(timeout=120) for p in procs]
        for p, (out, err) in zip(procs, outs):
            assert p.returncode == 0, err[-2000:]
            res = json.loads(out.strip().splitlines()[-1])
            assert res["rebuilt"] is False and res["got"] is not None
        assert sorted(q.name for q in path.parent.iterdir() if not q.name.endswith(("-wal", "-shm"))) == [
            "cache.sqlite"]  # nothing renamed, no temporary left
        cache = ResponseCache(path)
        assert not cache.rebuilt and len(cache) == procs_per_trial
        cache.close()
    count("LLM cache: fresh cache opened by 6 processes at once", trials * procs_per_trial, trials * procs_per_trial)


def test_locked_cache_is_refused_not_renamed(tmp_path, monkeypatch):
    """A database another process keeps locked is not "corrupt": a clear error, the file stays."""
    import gapl.llm.cache as cache_mod
    from gapl.llm.cache import ResponseCache

    path = tmp_path / "c.sqlite"
    cache = ResponseCache(path)
    cache.put("k", "m", {"texts": ["x"]})
    cache.close()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sqlite3, time
        c = sqlite3.connect({str(path)!r}, isolation_level=None)
        c.execute("PRAGMA locking_mode=EXCLUSIVE")
        c.execute("BEGIN EXCLUSIVE")
        c.execute("INSERT OR REPLACE INTO responses VALUES ('h', 'm', '{{}}', 0)")
        print("locked", flush=True)
        time.sleep(120)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        monkeypatch.setattr(cache_mod, "BUSY_TIMEOUT_S", 1.0, raising=False)
        with pytest.raises(ConfigError, match=r"llm.cache_path='.*': another process holds a lock on it for over 1 s"):
            ResponseCache(path)
    finally:
        holder.kill()
        holder.wait()
    assert not list(tmp_path.glob("*corrupt*"))
    assert ResponseCache(path).get("k") == {"texts": ["x"]}  # the user's cache, intact
    count("LLM cache: database locked by another process", 1, 1)


def test_damaged_database_is_still_moved_aside_and_rebuilt(tmp_path):
    """The one case that is rebuilt: a regular file that sqlite reports as damaged (kept, never deleted)."""
    from gapl.llm.cache import ResponseCache

    path = tmp_path / "c.sqlite"
    cache = ResponseCache(path)
    for i in range(200):
        cache.put(f"k{i}", "m", {"texts": ["x" * 200]})
    cache.close()
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 3])
    cache = ResponseCache(path)
    assert cache.rebuilt and cache.moved_to is not None and cache.moved_to.read_bytes() == raw[: len(raw) // 3]
    assert len(cache) == 0
    count("LLM cache: truncated database (moved aside, kept)", 1, 1)


# =============================================================== 5. deeply nested JSON in an answer
DEEP = {
    "2000 [": "[" * 2000,
    "[1, x 333333": "[1," * 333333,
    "balanced, 100000 deep": "[" * 100_000 + "]" * 100_000,
    "explanation 3000 deep": VALID.replace('"x"', "[" * 3000 + "]" * 3000, 1),
    "objects 50000 deep": '{"a":' * 50_000 + "1" + "}" * 50_000,
}


@pytest.mark.parametrize("name", list(DEEP))
def test_deeply_nested_answer_is_invalid_not_a_crash(name):
    from gapl.llm.parsing import ParseError, parse_effects

    with pytest.raises(ParseError):
        parse_effects(DEEP[name])
    count("LLM answer: deeply nested JSON (parse_effects)", 1, 1)


def test_deeply_nested_answer_from_a_server_is_a_counted_parse_failure(fake_key):
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    texts = [DEEP["2000 ["], DEEP["balanced, 100000 deep"], DEEP["explanation 3000 deep"], DEEP["objects 50000 deep"]]
    with FakeOpenAI([f"text:{t}" for t in texts] + ["ok"]) as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          n_samples=1, parse_retries=len(texts), max_answer_chars=1_000_000,
                                          max_failure_ratio=1.0))
        effects, ok = ev.evaluate([state()], 10)
        ev.close()
    assert ok[0] and np.isfinite(effects).all()  # the answer after the hostile ones is used
    assert ev.counters.parse_failures == len(texts) and ev.counters.fallbacks == 0
    count("LLM answer: deeply nested JSON from a provider (evaluator)", len(texts), len(texts))


# =============================================================== 6. huge answers: llm.max_answer_chars, a linear scan
def test_max_answer_chars_is_a_config_field_of_the_recipes():
    from gapl.llm.evaluator import LLMConfig

    assert LLMConfig().max_answer_chars == 100_000
    with pytest.raises(ConfigError, match=r"max_answer_chars=10 is out of range; allowed values: integers in \[100, "):
        LLMConfig(max_answer_chars=10)
    for recipe in ("gapl_ppo", "evaluate"):
        cfg = compose(recipe, "llm.max_answer_chars=5000")
        assert LLMConfig(**cfg["llm"]).max_answer_chars == 5000


def test_answer_longer_than_max_answer_chars_is_invalid(fake_key):
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    padded = "Some thoughts. " * 400 + VALID  # a valid table after 6000 characters of prose
    for limit, valid in ((5000, False), (20_000, True)):
        with FakeOpenAI(default=f"text:{padded}") as srv:
            ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                              n_samples=1, parse_retries=0, max_answer_chars=limit))
            _, ok = ev.evaluate([state()], 10)
            ev.close()
        assert bool(ok[0]) is valid and ev.counters.parse_failures == (0 if valid else 1)
    count("LLM answer: longer than llm.max_answer_chars", 1, 1)


ADVERSARIAL_1MB = {
    "{ x 1e6": "{" * 1_000_000,
    "[ x 1e6": "[" * 1_000_000,
    "[1, x 333333": "[1," * 333_333,
    "{ x 1e6 then }": "{" * 1_000_000 + "}",
    "[{ x 5e5 then ]": "[{" * 500_000 + "]",
    "[] x 5e5": "[]" * 500_000,
}


@pytest.mark.parametrize("name", list(ADVERSARIAL_1MB))
def test_1mb_adversarial_answer_is_rejected_fast(name):
    """The default llm.max_answer_chars rejects a 1 MB answer unread; with the limit lifted the
    scan itself is linear (before: 1 MB of '{' took 174 s). bench/bench_parser.py gives the figures."""
    from gapl.llm.parsing import DEFAULT_MAX_ANSWER_CHARS, ParseError, parse_effects

    text = ADVERSARIAL_1MB[name]
    t = time.perf_counter()
    with pytest.raises(ParseError, match="llm.max_answer_chars"):
        parse_effects(text, max_chars=DEFAULT_MAX_ANSWER_CHARS)
    assert time.perf_counter() - t < 0.05
    t = time.perf_counter()
    with pytest.raises(ParseError):
        parse_effects(text)  # no limit: the whole megabyte is scanned
    assert time.perf_counter() - t < 2.0
    count("LLM answer: 1 MB adversarial JSON", 1, 1)


def test_scan_still_finds_the_table_behind_prose_and_junk():
    from gapl.llm.parsing import parse_effects

    for text in ("<think>" + "{" * 200_000 + "</think>" + VALID, "[draft] [1, 2] " * 100 + VALID,
                 "```json\n" + VALID + "\n```", '{"effects": ' + VALID + "}"):
        effects, _ = parse_effects(text)
        assert effects.shape == (5, 4) and np.isfinite(effects).all()


# =============================================================== 7. a server that drips its answer
def test_dripping_server_is_cut_off_at_llm_timeout(fake_key, caplog):
    """One byte every 1.5 s with llm.timeout=2: before, ~150 s of silence per request; now each
    request ends at 2 s, counts as a transport error, and the state gets the marked fallback."""
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    caplog.set_level(logging.WARNING, logger="gapl.llm")
    result = {}
    with FakeOpenAI(default="drip:1.5") as srv:
        ev = LLMEffectEvaluator(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None,
                                          timeout=2.0, num_retries=1, backoff=0.01, max_failure_ratio=1.0))

        def work():
            t = time.perf_counter()
            result["out"] = ev.evaluate([state()], 10)
            result["s"] = time.perf_counter() - t

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        thread.join(30)
        assert not thread.is_alive(), "llm.timeout=2 did not bound a request to a dripping server"
        deadline = time.time() + 10
        while srv.disconnects < 2 and time.time() < deadline:  # the client hung up: nothing left dripping
            time.sleep(0.1)
        disconnects = srv.disconnects
        ev.close()
    _, ok = result["out"]
    assert not ok[0] and ev.counters.fallbacks == 1
    assert ev.counters.calls == 2 and ev.counters.transport_errors == 2  # 1 try + 1 retry, each cut at 2 s
    assert 3.9 < result["s"] < 8.0, result["s"]
    assert disconnects == 2
    assert any("llm.timeout=2 s" in r.getMessage() for r in caplog.records)
    count("provider: server drips one byte every 1.5 s (llm.timeout=2)", 2, 2)


def test_provider_check_is_bounded_by_llm_timeout_too(fake_key):
    from gapl.llm.evaluator import LLMConfig, check_provider

    with FakeOpenAI(["ok"], default="drip:1.5") as srv:
        cfg = LLMConfig(model="openai/fake-model", api_base=srv.api_base, timeout=2.0, cache_path=None)
        assert check_provider(cfg) is True  # answered (and litellm's client is warm)
        t = time.perf_counter()
        assert check_provider(cfg) is False  # cut at 2 s, transient: a warning, the run goes on
        assert 1.9 < time.perf_counter() - t < 4.0
    count("provider: dripping server at the provider check", 1, 1)


# =============================================================== 8. damage inside one cache row
_RERUN = textwrap.dedent("""
    import json, sys
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator
    ev = LLMEffectEvaluator(LLMConfig(cache_path=sys.argv[1]))
    effects, ok = ev.evaluate(json.loads(sys.argv[2]), 10)
    ev.close()
    c = ev.counters
    print(json.dumps({"ok": ok.tolist(), "calls": c.calls, "hits": c.cache_hits, "misses": c.cache_misses,
                      "unreadable": getattr(c, "cache_unreadable", None), "stats": getattr(ev.cache, "stats", None),
                      "effects": effects.tolist()}))
""")


def _rerun(path: Path) -> dict:
    """One run of the evaluator (offline backend) over two states, in its own process."""
    res = subprocess.run([sys.executable, "-c", _RERUN, str(path), json.dumps([state(0), state(1)])], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_invalid_utf8_inside_a_cache_row_is_a_counted_miss_and_replaced(tmp_path):
    path = tmp_path / "c.sqlite"
    first = _rerun(path)  # a real cache with two rows, written by a real run
    assert first["ok"] == [True, True] and (first["calls"], first["misses"]) == (2, 2)
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")  # every row in the database file itself
    conn.close()
    raw = bytearray(path.read_bytes())
    at = raw.index(b"Explanation")  # inside the first stored answer's JSON text
    raw[at:at + 4] = b"\xff\xfe\xff\xfe"
    path.write_bytes(bytes(raw))
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA quick_check").fetchone()[0] == "ok"  # the damage passes quick_check
    conn.close()
    second = _rerun(path)
    assert second["ok"] == [True, True]
    assert (second["calls"], second["hits"], second["misses"], second["unreadable"]) == (1, 1, 1, 1)
    assert second["stats"]["unreadable"] == 1
    np.testing.assert_allclose(second["effects"], first["effects"])  # the fresh answer is the same estimate
    third = _rerun(path)  # the row was replaced: every state is a hit again
    assert (third["calls"], third["hits"], third["unreadable"]) == (0, 2, 0)
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()
    count("LLM cache: invalid UTF-8 inside one row", 1, 1)


def test_unreadable_cached_values_are_misses(tmp_path):
    """Rows that decode but are not a stored answer (not JSON, not an object, texts that do not
    validate) are counted misses too, and replaced."""
    from gapl.llm.cache import ResponseCache
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    path = tmp_path / "c.sqlite"
    ev = LLMEffectEvaluator(LLMConfig(cache_path=str(path)))
    ev.evaluate([state(0)], 10)
    key = ev.cache.conn.execute("SELECT key FROM responses").fetchone()[0]
    ev.close()
    for bad in ("not json", "[1, 2]", json.dumps({"texts": ["no table here"]}), json.dumps({"texts": []}),
                json.dumps({"other": 1})):
        conn = sqlite3.connect(path)
        conn.execute("UPDATE responses SET value = ? WHERE key = ?", (bad, key))
        conn.commit()
        conn.close()
        ev = LLMEffectEvaluator(LLMConfig(cache_path=str(path)))
        _, ok = ev.evaluate([state(0)], 10)
        ev.close()
        assert ok[0] and (ev.counters.calls, ev.counters.cache_unreadable, ev.counters.cache_misses) == (1, 1, 1)
        assert json.loads(ResponseCache(path).get(key)["texts"][0])  # replaced by the fresh answer
    count("LLM cache: rows that are not a stored answer", 5, 5)


# =============================================================== 12. unknown provider, before any work
def test_check_provider_unknown_provider_shows_litellm_message():
    from gapl.llm.evaluator import LLMConfig, check_provider

    with pytest.raises(ConfigError, match=r"llm.model='nosuchprov/model': the provider check \(one request, before "
                                          r"any work\) failed: BadRequestError: .*LLM Provider NOT provided"):
        check_provider(LLMConfig(model="nosuchprov/model", cache_path=None))
    count("provider: unknown provider (check_provider)", 1, 1)


def test_check_provider_against_a_local_server(fake_key, caplog):
    from gapl.llm.evaluator import LLMConfig, check_provider

    with FakeOpenAI(["ok"]) as srv:
        assert check_provider(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None))
        assert len(srv.requests) == 1
    with FakeOpenAI(default="400") as srv:  # a bad request: stop, with the server's own message
        with pytest.raises(ConfigError, match=r"provider check .* failed: BadRequestError: .*fake 400"):
            check_provider(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None))
        assert len(srv.requests) == 1
    caplog.set_level(logging.WARNING, logger="gapl.llm")
    with FakeOpenAI(default="500") as srv:  # transient: a warning, the run goes on (max_failure_ratio guards it)
        assert check_provider(LLMConfig(model="openai/fake-model", api_base=srv.api_base, cache_path=None)) is False
        assert len(srv.requests) == 1
    assert any("transient error" in r.getMessage() for r in caplog.records)
    # the offline backends need no request
    assert check_provider(LLMConfig(cache_path=None))
    assert KEY not in caplog.text


def test_gapl_ppo_unknown_provider_stops_before_the_warmup(tmp_path):
    t = time.perf_counter()
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=merge",
                          f"out={tmp_path / 'run'}", f"warmup.out={tmp_path / 'wu'}", f"grounder.out={tmp_path / 'g'}",
                          "warmup.samples=40", "warmup.workers=1", "grounder.max_epochs=2", "ppo.total_frames=32",
                          "ppo.frames_per_batch=16", "ppo.num_envs=1", "ppo.minibatch=16", "env.vehicles_count=5",
                          "eval.episodes=0", f"llm.cache_path={tmp_path / 'c.sqlite'}", "llm.model=nosuchprov/model",
                          "progress=false"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t
    assert res.returncode == 2, res.stderr[-3000:]
    assert "error: llm.model='nosuchprov/model': the provider check (one request, before any work) failed: " \
           "BadRequestError: litellm.BadRequestError: LLM Provider NOT provided" in res.stderr
    assert not (tmp_path / "wu").exists() and not (tmp_path / "g").exists()
    assert "Traceback" not in res.stderr
    print(f"unknown provider: exit 2 after {wall:.1f} s")
    count("provider: unknown provider (recipes/gapl_ppo.py)", 1, 1)


def test_evaluate_unknown_provider_stops_before_any_episode(tmp_path):
    cfg = compose("evaluate", "planner=reflexion", "scenario=merge", "episodes=1", "seeds=[0]", "workers=1",
                  f"out={tmp_path / 'out'}", "llm.model=nosuchprov/model", f"llm.cache_path={tmp_path / 'c.sqlite'}",
                  "progress=false")
    with pytest.raises(ConfigError, match=r"llm.model='nosuchprov/model': the provider check .*LLM Provider NOT "
                                          r"provided"):
        evaluate.run(cfg)
    assert not (tmp_path / "out").exists()
    count("provider: unknown provider (recipes/evaluate.py)", 1, 1)
