"""collector.kind=multi_sync and collector.backend=ray (gapl.decision.pipeline.TrainingCollection): the same
batches, rewards and counters as the in-process stack, the current policy in every batch, checkpoints and resume;
batched cache writes."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from recipe_calls import exit_2_stderr

ROOT = Path(__file__).resolve().parents[2]


def _grounder(tmp_path):
    from gapl.envs import FEATURES
    from gapl.grounder.model import GrounderConfig, build_grounder
    from gapl.grounder.train import save_grounder

    ckpt = tmp_path / "g.pt"
    torch.manual_seed(0)
    save_grounder(ckpt, build_grounder(GrounderConfig(n_vehicles=5, d_model=16)), {"scenario": "merge",
                                                                                 "features": list(FEATURES)})
    return ckpt


def _cfg(**collector):
    return {"scenario": "merge", "preset": "gapl", "seed": 0,
            "decision": {"alpha": 0.9, "utility_baseline": "actions", "env_reward_norm": "running", "w_llm": 0.3,
                         "w_gro": 0.6, "w_env": 0.1, "top_n": 5},
            "warmup": {"horizon": 10}, "ppo": {"seq_len": 4, "num_envs": 2}, "env": {"vehicles_count": 5, "knobs": {}},
            "llm": {"cache_path": None}, "collector": collector}


def _cycle_policy():
    step = [0]

    def policy(td):
        td.set("action", torch.full(td.batch_size, step[0] % 5, dtype=torch.int64))
        step[0] += 1
        return td

    return policy


def _setup(tmp_path):
    """(grounder checkpoint, a distiller of its statistics, the tiny merge config) of the split tests."""
    from gapl.decision.utility import Distiller
    from gapl.grounder.train import load_grounder

    ckpt = _grounder(tmp_path)
    g, _ = load_grounder(ckpt)
    return ckpt, Distiller(g.target_mean, g.target_std), _cfg(kind="multi_sync", workers=1)


def _rollout(cfg, ckpt, distiller, *, reward_stages: bool, effect_stages: bool = True):
    """45 steps of 2 serial envs (several episodes) with the cycling policy: ``(td, Nor(r_env), evaluator)``."""
    from gapl.decision.pipeline import make_gapl_env_from_config
    from gapl.decision.utility import RunningNorm
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    norm, ev = RunningNorm(), LLMEffectEvaluator(LLMConfig(cache_path=None))
    env = make_gapl_env_from_config(cfg, ckpt, distiller, norm, ev, num_envs=2, seed=3, batched="serial",
                                    reward_stages=reward_stages, effect_stages=effect_stages)
    td = env.rollout(45, _cycle_policy(), break_when_any_done=False)  # [2, 45]
    env.close()
    return td, norm, ev


def test_reward_stages_in_main_process_equal_the_in_env_stack(tmp_path):
    """multi_sync's split (env side in workers, distiller + shaped reward after collection) gives the
    single stack's rewards bit for bit, across episode ends, and the same Nor(r_env) statistics."""
    from gapl.decision.pipeline import RewardStages
    from gapl.transforms import ADVICE_REWARD_KEY, ENV_REWARD_KEY, U_ENV_KEY, U_GRO_KEY, U_LLM_KEY

    ckpt, distiller, cfg = _setup(tmp_path)
    norms, batches = [], []
    for split in (False, True):
        td, norm, _ = _rollout(cfg, ckpt, distiller, reward_stages=not split)
        if split:
            stages = RewardStages(cfg, distiller, norm)
            td = torch.cat([stages(td[:, :20].clone()), stages(td[:, 20:].clone())], dim=1)  # two batches
        norms.append(norm.state_dict())
        batches.append(td)
    full, split = batches
    assert bool(full["next", "done"].any())  # an episode ended inside the rollout
    for key in ("reward", ENV_REWARD_KEY, U_LLM_KEY, U_GRO_KEY, U_ENV_KEY, ADVICE_REWARD_KEY, "episode_reward",
                ("gapl", "episode_env_reward")):
        key = ("next", *((key,) if isinstance(key, str) else key))
        assert torch.equal(full[key], split[key]), key
    assert torch.equal(full["episode_reward"], split["episode_reward"])
    assert all(torch.equal(norms[0][k], norms[1][k]) for k in norms[0])
    assert float(norms[1]["count"]) == 90


def test_effects_of_the_batch_in_main_process_equal_the_in_env_stages(tmp_path):
    """collector.effects=batch (env side without the LLM stage and the grounder, EffectStages on each batch): the
    same LLM effects, candidates and shaped rewards bit for bit as the in-env stages, the grounder's to float
    rounding, across episode ends; the LLM counters count each root state once."""
    from gapl.decision.pipeline import EffectStages, RewardStages
    from gapl.transforms import GRO_EFFECTS_KEY, LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY, LLM_VALID_KEY

    ckpt, distiller, cfg = _setup(tmp_path)
    batches, counters = [], []
    for batch_mode in (False, True):
        td, norm, ev = _rollout(cfg, ckpt, distiller, reward_stages=not batch_mode, effect_stages=not batch_mode)
        if batch_mode:
            assert LLM_EFFECTS_KEY not in td.keys(True) and GRO_EFFECTS_KEY not in td.keys(True)
            effects, rewards = EffectStages(cfg, ckpt, ev), RewardStages(cfg, distiller, norm)
            td = torch.cat([rewards(effects(td[:, :20].clone())), rewards(effects(td[:, 20:].clone()))], dim=1)
        batches.append(td)
        counters.append(ev.counters)
    inline, batched = batches
    assert bool(inline["next", "done"].any())
    for key in ("observation", "action", LLM_EFFECTS_KEY, LLM_VALID_KEY, LLM_CANDIDATES_KEY, ("next", "reward"),
                ("next", "episode_reward")):
        assert torch.equal(inline[key], batched[key]), key
    assert torch.allclose(inline[GRO_EFFECTS_KEY], batched[GRO_EFFECTS_KEY], rtol=0, atol=1e-5)
    assert counters[1].steps == counters[1].calls == 90  # the 2 x 45 root states, each once
    assert counters[0].steps > 90  # the in-env stage also evaluates every next state and each reset's


@pytest.mark.parametrize("backend,effects", [("local", "step"), ("local", "auto"), ("ray", "auto")])
def test_multi_sync_batches_come_from_the_current_policy(tmp_path, backend, effects):
    """Frames per batch as asked, [num_envs, T] batches, and the weights of the update before each batch;
    ``backend=ray``: the same from two actors of TorchRL's RayCollector on an embedded Ray (stopped after).
    ``effects``: the LLM stage in the workers (``step``, counters gathered from them) or on each batch here
    (``auto`` = ``batch``)."""
    from gapl.decision.pipeline import CollectorConfig, TrainingCollection
    from gapl.decision.policy import make_actor_critic
    from gapl.decision.utility import Distiller, RunningNorm
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    ckpt = _grounder(tmp_path)
    cfg = _cfg(kind="multi_sync", workers=2, backend=backend, effects=effects)
    from gapl.grounder.train import load_grounder

    g, _ = load_grounder(ckpt)
    ev = LLMEffectEvaluator(LLMConfig(cache_path=None))
    col = TrainingCollection(cfg, ckpt, Distiller(g.target_mean, g.target_std), RunningNorm(), ev,
                             collector=CollectorConfig(**cfg["collector"]), seed=0)
    n_obs = col.env.observation_spec["observation"].shape[-2:]
    actor, _ = make_actor_critic(col.env.action_spec, 4, n_obs[0], n_obs[1], d_model=16)
    with torch.no_grad():
        actor(col.probe())
    try:
        shapes, actions = [], []
        for i, batch in enumerate(col.collector(actor, 16, 48)):
            batch = col.postprocess(batch)
            shapes.append(tuple(batch.shape))
            actions.append(batch["action"])
            with torch.no_grad():  # "the update": the policy now always picks action 3 (FASTER)
                last = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]
                last.weight.zero_()
                last.bias.copy_(torch.tensor([-50.0, -50.0, -50.0, 50.0, -50.0]) * (i + 1))
    finally:
        col.close()
    assert shapes == [(2, 8)] * 3 and col.workers == 2
    assert CollectorConfig("multi_sync", 2).workers_for(1) == 1 and CollectorConfig("multi_sync", 4).workers_for(6) == 3
    assert not bool((actions[0] == 3).all())  # the initial policy samples
    assert bool((actions[1] == 3).all()) and bool((actions[2] == 3).all())
    assert col.effects == ("step" if effects == "step" else "batch")
    c = ev.counters
    if effects == "step":  # the workers' LLM counters reached the main evaluator: every state once (resets, steps)
        assert c.steps >= 2 + 48
    else:  # the batches' root states, evaluated here
        assert c.steps == 48
    assert c.calls == c.cache_misses == c.steps and c.fallbacks == 0
    if backend == "ray":
        import ray

        assert not ray.is_initialized()  # the embedded Ray the collection started is stopped


def test_batched_cache_writes_keep_lookups_and_counters_exact(tmp_path):
    from gapl.decision.pipeline import make_gapl_env
    from gapl.llm.cache import ResponseCache
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    cache = ResponseCache(tmp_path / "c.sqlite")
    with cache.batched():
        cache.put("k1", "m", {"texts": ["a"]})
        assert cache.lookup("k1") == ({"texts": ["a"]}, False) and len(cache) == 0  # queued, found, not written
        with cache.batched():
            cache.put("k2", "m", {"texts": ["b"]})
        assert len(cache) == 0  # nested: written at the end of the outer block
    assert len(cache) == 2 and cache.get("k2") == {"texts": ["b"]} and cache.stats["hits"] == 2
    cache.close()

    counters = []
    for _ in range(2):  # the same seeded rollout twice on one cache: misses first, then hits only
        ev = LLMEffectEvaluator(LLMConfig(cache_path=str(tmp_path / "llm.sqlite")))
        env = make_gapl_env("merge", preset="wo_sim", num_envs=2, vehicles_count=5, seed=1, evaluator=ev,
                            batched="serial", reward_stages=False)
        td = env.rollout(12, _cycle_policy(), break_when_any_done=False)
        env.close()
        counters.append(ev.counters)
        n = len(ResponseCache(tmp_path / "llm.sqlite"))
        ev.close()
    first, second = counters
    resets = int(td["next", "done"].sum())
    assert first.steps == second.steps == 2 + 24 + resets
    assert first.cache_hits + first.cache_misses == first.steps  # every state counted once
    assert first.calls == first.cache_misses == n and first.cache_misses > 0
    assert second.calls == 0 and second.cache_misses == 0 and second.cache_hits == first.cache_hits + first.cache_misses


def _tiny(tmp_path, *extra):
    return [sys.executable, str(ROOT / "recipes" / "gapl_ppo.py"), "scenario=merge", f"out={tmp_path / 'run'}",
            "warmup.samples=40", "warmup.workers=1", f"warmup.out={tmp_path / 'wu'}", f"grounder.out={tmp_path / 'g'}",
            "grounder.max_epochs=2", "ppo.num_envs=2", "ppo.frames_per_batch=32", "ppo.minibatch=16", "ppo.epochs=1",
            "eval.episodes=0", f"llm.cache_path={tmp_path / 'c.sqlite'}", "progress=false", "env.vehicles_count=5",
            "ppo.d_model=16", "collector.kind=multi_sync", "collector.workers=2", *extra]


def test_multi_sync_run_counts_frames_and_llm_states_and_writes_a_loadable_checkpoint(tmp_path):
    """Also the advice credited to its own step (decision.advice_credit=step): the advice key comes with the
    multi_sync batches."""
    from gapl.decision.policy import make_actor_critic

    res = subprocess.run(_tiny(tmp_path, "ppo.total_frames=64", "checkpoint_every=1", "decision.advice_credit=step"),
                         cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    history = json.loads((out / "history.json").read_text())
    assert summary["frames"] == 64 and [h["frames"] for h in history] == [32, 64]
    llm = summary["llm_train"]
    # collector.effects=auto is batch here: each batch's 32 root states once
    assert llm["steps"] == 64
    assert llm["cache_hits"] + llm["cache_misses"] == llm["steps"] and llm["calls"] == llm["cache_misses"]
    assert llm["fallbacks"] == 0
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["frames"] == 64 and state["batch"] == 2 and float(state["reward_norm"]["count"]) == 64
    from torchrl.data import Categorical

    actor, _ = make_actor_critic(Categorical(5), 4, 5, 5, d_model=16)
    actor(__import__("tensordict").TensorDict({"observation_stack": torch.zeros(4, 5, 5)}, []))
    actor.load_state_dict(state["actor"])


def test_multi_sync_run_killed_then_resumed(tmp_path):
    cmd = _tiny(tmp_path, "preset=wo_distiller", "ppo.total_frames=128", "checkpoint_every=1")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    state_path = tmp_path / "run" / "checkpoint.pt"
    try:
        deadline = time.time() + 600
        while not state_path.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        assert state_path.exists(), "no checkpoint before the kill"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its collector workers
        proc.wait()
    done = torch.load(state_path, weights_only=False)["frames"]
    assert 32 <= done < 128
    res = subprocess.run(_tiny(tmp_path, "preset=wo_distiller", "ppo.total_frames=128", "checkpoint_every=1",
                               "resume=true"), cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [h["frames"] for h in history] == list(range(32, 129, 32))
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["frames"] == 128


BAD_COLLECTOR = [("collector.kind=async", "collector.kind='async'"),
                 ("collector.workers=0", "collector.workers=0"),
                 ("collector.backend=spark", "collector.backend='spark'"),
                 ("collector.backend=ray collector.kind=single", "collector.kind='single' is local only"),
                 ("collector.address=auto", "needs collector.backend=ray"),
                 ("collector.backend=ray collector.address=nowhere", "collector.address='nowhere' is not a Ray address"),
                 ("+collector.speed=1", "unknown key(s) ['speed']"),
                 ("collector.effects=often", "collector.effects='often'"),
                 ("collector.effects=batch collector.kind=single", "collector.kind=single runs the reward stages"),
                 ("collector.effects=batch decision.mask_actions=true", "decision.mask_actions=true: the policy")]


def test_bad_collector_config_fails_before_work_on_the_command_line(tmp_path):
    override, match = BAD_COLLECTOR[0]
    res = subprocess.run(_tiny(tmp_path, *override.split()), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and match in res.stderr
    assert not (tmp_path / "wu").exists()


@pytest.mark.parametrize("override,match", BAD_COLLECTOR[1:])
def test_bad_collector_config_fails_before_work(tmp_path, capsys, override, match):
    """The recipe's config and run_command over gapl.decision.train.run, in this process (recipe_calls)."""
    from gapl.decision import train

    assert match in exit_2_stderr(capsys, "gapl_ppo", train.run, *_tiny(tmp_path, *override.split())[2:])
    assert not (tmp_path / "wu").exists()
