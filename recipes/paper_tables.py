"""The paper's tables, regenerated: ``python recipes/paper_tables.py budget=small``.

Config: ``recipes/config/paper_tables.yaml``; how to run and what each budget shrinks:
``docs/paper_tables.md``.

The job is a plan of **cells**, each one directory under ``runs`` with a ``result.json`` written
atomically when it finishes:

* ``artifact``: warm-up data and grounder of one (scenario, N, L, samples), built with the same
  stage functions as ``recipes/gapl_ppo.py`` (so training reuses them instead of rebuilding);
  a larger warm-up of the same scenario and L starts from the smaller one's episodes (episode
  ``e`` depends only on the seed and ``e``, so it is a prefix);
* ``train``: one ``recipes/gapl_ppo.py`` run (scenario, preset, seed, warm-up size, L, weights);
* ``eval``: one ``recipes/evaluate.py`` run of one planner on one evaluation seed (a trained
  policy: the checkpoint of the training seed of the same number); every method sees the same
  episodes (env seeds depend only on (seed, episode)).

Cells shared by several tables (GAPL on highway is in Tables 1 and 2, Fig. 3 at L = 10 and
Appendix F's blue) are one cell. Cells run ``workers`` at a time, each in a fresh process; a
rerun skips finished cells, continues killed training runs from their checkpoint and refuses a
cell directory made with another config. Then the report: ``tables.md``, ``results.json``, PNGs.
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import importlib.util
import json
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from gapl.decision.pipeline import LEGACY_ENV_REWARD_NORM

warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", category=FutureWarning)

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"
TABLES = ("table1", "table2", "table3", "fig3", "appf", "table4")
BUDGETS = ("tiny", "small", "paper")
TOP_KEYS = ("budget", "tables", "out", "runs", "artifacts", "workers", "horizon", "dry_run", "report_only", "progress",
            "llm", "method_labels", "weight_configs", "case_study", "estimate", "budgets")
BUDGET_KEYS = ("seeds", "sensitivity_seeds", "frames", "frames_per_batch", "num_envs", "eval_episodes", "eval_max_steps", "warmup_samples",
               "vehicles_count", "grounder", "train_overrides", "table1", "table2", "table3", "fig3", "appf", "table4")
ESTIMATE_KEYS = ("train_frames_per_s", "warmup_samples_per_s", "env_steps_per_s", "episode_steps", "cell_start_s",
                 "grounder_s", "parallel_speedup", "score_steps_per_s")
# table metric -> (label, field of gapl.evaluation.metrics.EpisodeRecord, scale, lower is better; None: neither)
METRICS = {"cr": ("CR [%]", "crashed", 100.0, True), "success": ("Success [%]", "success", 100.0, False),
           "progress": ("Progress [m]", "progress", 1.0, False), "speed": ("Speed [m/s]", "mean_speed", 1.0, False),
           "entropy": ("Action entropy [bits] (modal action)", "action_entropy", 1.0, None),
           "ade": ("ADE [m]", "ade", 1.0, True), "fde": ("FDE [m]", "fde", 1.0, True),
           "reward": ("Reward (env return)", "env_return", 1.0, False)}
DRIVING = {"success", "progress", "mean_speed", "action_entropy"}
"""Fields that evaluation cells made before they existed lack: recomputed from their episodes.jsonl
where the records allow (:func:`gapl.evaluation.metrics.recompute_driving`), else n/a."""
SHAPED_METRIC = {"shaped": ("Shaped return (GAPL run's reward)", "shaped_return", 1.0, False)}
"""Table 1 only: each episode's return under the same-seed GAPL run's shaped reward (score cells)."""
ALL_METRICS = {**METRICS, **SHAPED_METRIC}
TRAINED = {"gapl": "gapl", "ppo": "wo_distiller"}  # Table 1 method -> training preset
PRESET_LABELS = {"gapl": "All (GAPL)", "wo_llm": "w/o LLM", "wo_sim": "w/o SIM", "wo_distiller": "w/o Distiller"}


# ------------------------------------------------------------------------------------ config


def _load_recipe(name: str):
    """A recipe module (``recipes/<name>.py``) without putting ``recipes/`` on ``sys.path``."""
    key = f"_gapl_recipe_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, ROOT / "recipes" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        spec.loader.exec_module(mod)
    return sys.modules[key]


def compose(recipe: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The resolved config ``python recipes/<recipe>.py k=v ...`` would run (no defaults lists there)."""
    from gapl.config import ConfigError

    base = OmegaConf.load(CONFIG_DIR / f"{recipe}.yaml")
    base.pop("hydra", None)
    OmegaConf.set_struct(base, True)
    for key, value in overrides.items():
        try:
            OmegaConf.update(base, key, value, merge=False)
        except Exception as err:  # omegaconf's errors for unknown keys
            raise ConfigError(f"recipes/{recipe}.py has no config field {key!r} (override {key}={value!r}): "
                              f"{type(err).__name__}") from None
    return OmegaConf.to_container(base, resolve=True)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"ppo": {"epochs": 1}}`` and ``{"ppo.epochs": 1}`` -> ``{"ppo.epochs": 1}`` (dotted override keys)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def cli(recipe: str, overrides: dict[str, Any]) -> str:
    """The equivalent command line of one cell."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if v is None:
            return "null"
        if isinstance(v, (list, tuple)):
            return "[" + ",".join(val(x) for x in v) + "]"
        return str(v)

    return f"python recipes/{recipe}.py " + " ".join(f"{k}={val(v)}" for k, v in overrides.items())


def validate(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check every field of this recipe's config before any work; returns the selected budget."""
    from gapl.config import ConfigError, check_choice, check_float, check_int, check_keys
    from gapl.envs import SCENARIOS
    from gapl.decision.pipeline import PRESETS
    from gapl.evaluation.planners import PLANNERS

    check_keys("config", cfg, TOP_KEYS)
    check_choice("budget", cfg["budget"], BUDGETS)
    tables = selected_tables(cfg)
    for t in tables:
        check_choice("tables[]", t, TABLES)
    check_int("workers", cfg["workers"], min_value=1, max_value=16)
    check_int("horizon", cfg["horizon"], min_value=1, max_value=100)
    for key in ("dry_run", "report_only", "progress"):
        check_choice(key, cfg[key], (True, False))
    check_keys("method_labels", cfg["method_labels"], PLANNERS)
    for name, w in cfg["weight_configs"].items():
        if not (isinstance(w, list) and len(w) == 3):
            raise ConfigError(f"weight_configs.{name}={w!r} must be [w_llm, w_gro, w_env]")
        for i, x in enumerate(w):
            check_float(f"weight_configs.{name}[{i}]", x, min_value=0.0, max_value=1.0)
        if not math.isclose(sum(w), 1.0, abs_tol=1e-6):
            raise ConfigError(f"weight_configs.{name}={w!r} must sum to 1 (the paper's constraint)")
    check_keys("case_study", cfg["case_study"], ("scenarios", "methods"))
    for s in cfg["case_study"]["scenarios"]:
        check_choice("case_study.scenarios[]", s, SCENARIOS)
    for m in cfg["case_study"]["methods"]:
        check_choice("case_study.methods[]", m, PLANNERS)
    est = cfg["estimate"]
    check_keys("estimate", est, ESTIMATE_KEYS)
    for key in ("train_frames_per_s", "warmup_samples_per_s", "env_steps_per_s", "episode_steps"):
        for s in SCENARIOS:
            if s not in est[key]:
                raise ConfigError(f"estimate.{key} lacks scenario {s!r}; allowed keys: {list(SCENARIOS)}")
            check_float(f"estimate.{key}.{s}", est[key][s], min_value=0.0, min_inclusive=False)
    for key in ("cell_start_s", "grounder_s"):
        check_float(f"estimate.{key}", est[key], min_value=0.0)
    check_float("estimate.parallel_speedup", est["parallel_speedup"], min_value=0.0, min_inclusive=False)
    check_float("estimate.score_steps_per_s", est["score_steps_per_s"], min_value=0.0, min_inclusive=False)
    check_keys("budgets", cfg["budgets"], BUDGETS)
    for name in (cfg["budget"], "paper"):  # the report puts the budget beside the paper's
        if name not in cfg["budgets"]:
            raise ConfigError(f"budgets.{name} is missing; allowed keys: {list(BUDGETS)}")

    name = cfg["budget"]
    b = cfg["budgets"][name]
    p = f"budgets.{name}"
    check_keys(p, b, BUDGET_KEYS)
    missing = sorted(set(BUDGET_KEYS) - set(b))
    if missing:
        raise ConfigError(f"{p} lacks {missing}; every budget sets {list(BUDGET_KEYS)}")
    for key in ("seeds", "sensitivity_seeds"):
        seeds = b[key]
        if not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds):
            raise ConfigError(f"{p}.{key}={seeds!r} must be a non-empty list of distinct integers, e.g. [0,1]")
        for s in seeds:
            check_int(f"{p}.{key}[]", s, min_value=0)
    check_int(f"{p}.frames_per_batch", b["frames_per_batch"], min_value=1)
    check_int(f"{p}.frames", b["frames"], min_value=b["frames_per_batch"])
    check_int(f"{p}.num_envs", b["num_envs"], min_value=1, max_value=64)
    if b["frames_per_batch"] % b["num_envs"]:
        raise ConfigError(f"{p}.frames_per_batch={b['frames_per_batch']} must be a multiple of "
                          f"{p}.num_envs={b['num_envs']}")
    check_int(f"{p}.eval_episodes", b["eval_episodes"], min_value=1)
    if b["eval_max_steps"] is not None:
        check_int(f"{p}.eval_max_steps", b["eval_max_steps"], min_value=1)
    check_int(f"{p}.warmup_samples", b["warmup_samples"], min_value=1)
    check_int(f"{p}.vehicles_count", b["vehicles_count"], min_value=2, max_value=50)
    check_keys(f"{p}.grounder", b["grounder"], ("max_epochs", "patience"))
    if not isinstance(b["train_overrides"], dict):
        raise ConfigError(f"{p}.train_overrides={b['train_overrides']!r} must be a mapping of recipes/gapl_ppo.py "
                          "fields, e.g. {ppo.epochs: 1}")

    def scenarios(table):
        check_keys(f"{p}.{table}", b[table], {"table1": ("scenarios", "methods"), "table2": ("scenarios", "presets"),
                                              "fig3": ("scenarios", "lengths"), "appf": ("scenarios", "configs"),
                                              "table4": ("scenarios",)}[table])
        if not b[table]["scenarios"]:
            raise ConfigError(f"{p}.{table}.scenarios is empty; allowed values: {list(SCENARIOS)}")
        for s in b[table]["scenarios"]:
            check_choice(f"{p}.{table}.scenarios[]", s, SCENARIOS)

    for table in ("table1", "table2", "fig3", "appf", "table4"):
        scenarios(table)
    for m in b["table1"]["methods"]:
        check_choice(f"{p}.table1.methods[]", m, cfg["method_labels"])
    if "gapl" not in b["table1"]["methods"]:
        raise ConfigError(f"{p}.table1.methods must include 'gapl' (the tested method)")
    for pr in b["table2"]["presets"]:
        check_choice(f"{p}.table2.presets[]", pr, PRESETS)
    t3 = b["table3"]
    check_keys(f"{p}.table3", t3, ("scenario", "sizes", "paper_sizes"))
    check_choice(f"{p}.table3.scenario", t3["scenario"], SCENARIOS)
    if not t3["sizes"] or len(t3["sizes"]) != len(t3["paper_sizes"]):
        raise ConfigError(f"{p}.table3.sizes and paper_sizes must be non-empty lists of the same length")
    for x in t3["sizes"]:
        check_int(f"{p}.table3.sizes[]", x, min_value=0)
    for x in b["fig3"]["lengths"]:
        check_int(f"{p}.fig3.lengths[]", x, min_value=1, max_value=100)
    for c in b["appf"]["configs"]:
        check_choice(f"{p}.appf.configs[]", c, cfg["weight_configs"])
    for s in b["table4"]["scenarios"]:
        if s not in b["table1"]["scenarios"]:
            raise ConfigError(f"{p}.table4.scenarios[]={s!r} must be one of Table 1's scenarios "
                              f"{b['table1']['scenarios']} (Table 4 reads Table 1's evaluation records)")
    return b


def selected_tables(cfg: dict[str, Any]) -> list[str]:
    from gapl.config import ConfigError

    t = cfg["tables"]
    if t == "all":
        return list(TABLES)
    if isinstance(t, str):
        t = [t]
    if not isinstance(t, list) or not t:
        raise ConfigError(f"tables={t!r} must be 'all' or a list of {list(TABLES)}, e.g. tables=[table1,table4]")
    return list(t)


# -------------------------------------------------------------------------------------- plan


@dataclass
class Cell:
    """One unit of work: a directory, the job's config, the cells it needs, a time estimate."""

    key: str
    kind: str  # artifact | train | eval | score
    dir: Path
    recipe: str  # gapl_ppo | evaluate | shaped_return (artifact cells use gapl_ppo's stage functions)
    overrides: dict[str, Any]
    config: dict[str, Any]
    deps: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    estimate_s: float = 0.0

    @property
    def result_path(self) -> Path:
        return self.dir / "result.json"

    @property
    def done(self) -> bool:
        return self.result_path.exists()

    def result(self) -> dict[str, Any] | None:
        return json.loads(self.result_path.read_text())["result"] if self.done else None

    def command(self) -> str:
        if self.kind == "artifact":
            return cli("gapl_ppo", self.overrides) + "  # warm-up and grounder stages only"
        return cli(self.recipe, self.overrides)

    def spec(self) -> dict[str, Any]:
        """What a worker process needs (picklable)."""
        return {"key": self.key, "kind": self.kind, "dir": str(self.dir), "recipe": self.recipe,
                "config": self.config, "meta": self.meta, "command": self.command()}


def _wtag(w) -> str:
    return "wt" + "_".join(f"{x:g}" for x in w)


class PlanBuilder:
    """Builds the cells of every table, one cell per distinct job (cells are shared across tables)."""

    def __init__(self, cfg: dict[str, Any]):
        self.cfg = cfg
        self.b = cfg["budgets"][cfg["budget"]]
        self.runs = Path(cfg["runs"])
        self.art = Path(cfg["artifacts"])
        self.est = cfg["estimate"]
        self.cells: dict[str, Cell] = {}
        self.n = self.b["vehicles_count"]
        self.default_w = tuple(cfg["weight_configs"]["blue"]) if "blue" in cfg["weight_configs"] else (0.3, 0.6, 0.1)

    # ---------------------------------------------------------------- job configs

    def _artifact_paths(self, scenario, samples, horizon) -> tuple[Path, Path]:
        g = self.b["grounder"]
        stem = f"{scenario}-n{self.n}-L{horizon}-w{samples}"
        return self.art / "warmup" / stem, self.art / "grounder" / f"{stem}-e{g['max_epochs']}p{g['patience']}"

    def _train_overrides(self, scenario, preset, seed, samples, horizon, weights, out) -> dict[str, Any]:
        wu, gr = self._artifact_paths(scenario, samples, horizon)
        b = self.b
        o = {"scenario": scenario, "preset": preset, "seed": seed, "out": str(out), "resume": True, "progress": False,
             "env.vehicles_count": self.n, "warmup.samples": samples, "warmup.horizon": horizon,
             "warmup.workers": 1 if self.cfg["workers"] > 1 else 2, "warmup.out": str(wu), "grounder.out": str(gr),
             "grounder.max_epochs": b["grounder"]["max_epochs"], "grounder.patience": b["grounder"]["patience"],
             "llm.model": self.cfg["llm"]["model"], "llm.cache_path": self.cfg["llm"]["cache_path"],
             "decision.w_llm": weights[0], "decision.w_gro": weights[1], "decision.w_env": weights[2],
             "ppo.num_envs": b["num_envs"], "ppo.total_frames": b["frames"],
             "ppo.frames_per_batch": b["frames_per_batch"], "eval.episodes": 1}
        o.update(flatten(b["train_overrides"]))
        return o

    def _eval_steps(self, scenario: str) -> int:
        """Decision steps of one evaluation cell (for the time estimate)."""
        return self.b["eval_episodes"] * min(self.est["episode_steps"][scenario], self.b["eval_max_steps"] or 10**9)

    def _add(self, cell: Cell) -> Cell:
        old = self.cells.get(cell.key)
        if old is None:
            self.cells[cell.key] = cell
            return cell
        return old

    # ---------------------------------------------------------------- cells

    def artifact(self, scenario: str, samples: int, horizon: int) -> Cell:
        wu, gr = self._artifact_paths(scenario, samples, horizon)
        key = f"artifact/{wu.name}-e{self.b['grounder']['max_epochs']}p{self.b['grounder']['patience']}"
        if key in self.cells:
            return self.cells[key]
        o = self._train_overrides(scenario, "gapl", 0, samples, horizon, self.default_w, self.runs / "artifacts")
        o["warmup.workers"] = 2  # artifacts are built before most training cells: both cores
        rate = self.est["warmup_samples_per_s"][scenario] * 10.0 / horizon
        cell = Cell(key, "artifact", self.runs / "cells" / key, "gapl_ppo", o, compose("gapl_ppo", o),
                    meta={"scenario": scenario, "samples": samples, "horizon": horizon, "warmup": str(wu),
                          "grounder": str(gr / "grounder.pt"), "samples_per_s": rate},
                    estimate_s=self.est["cell_start_s"] + samples / rate + self.est["grounder_s"])
        return self._add(cell)

    def train(self, scenario: str, preset: str, seed: int, samples: int | None = None, horizon: int | None = None,
              weights: tuple[float, float, float] | None = None) -> Cell:
        samples = self.b["warmup_samples"] if samples is None else samples
        horizon = self.cfg["horizon"] if horizon is None else horizon
        weights = tuple(weights or self.default_w)
        name = f"{preset}-w{samples}-L{horizon}" + ("" if preset == "wo_distiller" else f"-{_wtag(weights)}")
        key = f"train/{scenario}/{name}-s{seed}"
        if key in self.cells:
            return self.cells[key]
        art = self.artifact(scenario, samples, horizon)
        out = self.runs / key
        o = self._train_overrides(scenario, preset, seed, samples, horizon, weights, out)
        fps = self.est["train_frames_per_s"][scenario] * (1.2 if preset == "wo_distiller" else 1.0)
        cell = Cell(key, "train", out, "gapl_ppo", o, compose("gapl_ppo", o), deps=(art.key,),
                    meta={"scenario": scenario, "preset": preset, "seed": seed, "samples": samples,
                          "horizon": horizon, "weights": list(weights), "name": name},
                    estimate_s=self.est["cell_start_s"] + self.b["frames"] / fps)
        return self._add(cell)

    def evaluation(self, scenario: str, planner: str, seed: int, train: Cell | None = None) -> Cell:
        from gapl.evaluation.planners import NEEDS_GROUNDER

        b = self.b
        if train is not None:
            key = f"eval/{scenario}/{train.meta['name']}-s{seed}"
            horizon = train.meta["horizon"]
        else:
            key = f"eval/{scenario}/{planner}-s{seed}"
            horizon = self.cfg["horizon"]
        if key in self.cells:
            return self.cells[key]
        art = self.artifact(scenario, b["warmup_samples"], self.cfg["horizon"])
        out = self.runs / key
        o = {"planner": planner, "scenario": scenario, "episodes": b["eval_episodes"], "seeds": [seed], "workers": 1,
             "max_steps": b["eval_max_steps"], "grounder": art.meta["grounder"], "env.vehicles_count": self.n,
             "planner_options.horizon": horizon, "llm.model": self.cfg["llm"]["model"],
             "llm.cache_path": self.cfg["llm"]["cache_path"], "out": str(out), "progress": False}
        deps: tuple[str, ...] = ()
        if train is not None:
            o["checkpoint"] = str(train.dir / "checkpoint.pt")
            deps = (train.key,)
        elif planner in NEEDS_GROUNDER:
            deps = (art.key,)
        steps = self._eval_steps(scenario)
        per_step = 1.0 / self.est["env_steps_per_s"][scenario]
        if planner == "rollout":
            per_step *= 1 + 3 * horizon  # top_k = 3 candidates simulated for L steps each
        cell = Cell(key, "eval", out, "evaluate", o, compose("evaluate", o), deps=deps,
                    meta={"scenario": scenario, "planner": planner, "seed": seed,
                          "train": train.key if train is not None else None},
                    estimate_s=self.est["cell_start_s"] + steps * per_step)
        return self._add(cell)

    def score(self, evaluation: Cell, gapl_run: Cell) -> Cell:
        """Shaped return of ``evaluation``'s episodes under ``gapl_run``'s reward (recipes/shaped_return.py)."""
        key = "score/" + evaluation.key.split("/", 1)[1]
        if key in self.cells:
            return self.cells[key]
        out = self.runs / key
        o = {"episodes": str(evaluation.dir / "episodes.jsonl"), "checkpoint": str(gapl_run.dir / "checkpoint.pt"),
             "out": str(out), "progress": False}
        scenario = evaluation.meta["scenario"]
        steps = self._eval_steps(scenario)
        cell = Cell(key, "score", out, "shaped_return", o, compose("shaped_return", o),
                    deps=(evaluation.key, gapl_run.key),
                    meta={"scenario": scenario, "planner": evaluation.meta["planner"], "seed": evaluation.meta["seed"],
                          "gapl_run": gapl_run.key},
                    estimate_s=self.est["cell_start_s"] + steps / self.est["score_steps_per_s"])
        return self._add(cell)

    def method(self, scenario: str, method: str, seeds: list[int] | None = None, **train_kw) -> dict[str, Any]:
        """One table entry: a method on a scenario over ``seeds`` (default: the budget's) -> its cells."""
        evals, trains = [], []
        for seed in seeds or self.b["seeds"]:
            if method in TRAINED or "preset" in train_kw:
                preset = train_kw.get("preset", TRAINED.get(method))
                kw = {k: v for k, v in train_kw.items() if k != "preset"}
                t = self.train(scenario, preset, seed, **kw)
                trains.append(t.key)
                planner = "gapl" if preset == "gapl" else "ppo"
                evals.append(self.evaluation(scenario, planner, seed, t).key)
            else:
                evals.append(self.evaluation(scenario, method, seed).key)
        return {"scenario": scenario, "evals": evals, "trains": trains}


def make_plan(cfg: dict[str, Any]) -> tuple[dict[str, Cell], dict[str, list[dict[str, Any]]]]:
    """All cells, and per table its entries (each: labels + the eval/train cells it reads)."""
    pb = PlanBuilder(cfg)
    b = pb.b
    tables: dict[str, list[dict[str, Any]]] = {}
    tables["table1"] = [{**pb.method(s, m), "method": m} for s in b["table1"]["scenarios"]
                        for m in b["table1"]["methods"]]
    for e in tables["table1"]:  # seed i's episodes scored by the GAPL run of seed i (same scenario)
        e["scores"] = [pb.score(pb.cells[k], pb.train(e["scenario"], "gapl", seed)).key
                       for k, seed in zip(e["evals"], b["seeds"])]
    tables["table2"] = [{**pb.method(s, "gapl", preset=pr), "preset": pr} for s in b["table2"]["scenarios"]
                        for pr in b["table2"]["presets"]]
    t3, sens = b["table3"], b["sensitivity_seeds"]
    tables["table3"] = []
    for size, paper_size in zip(t3["sizes"], t3["paper_sizes"]):
        if size == 0:  # no grounder: the LLM-only preset (psi on the LLM's effects)
            entry = pb.method(t3["scenario"], "gapl", sens, preset="wo_sim")
        else:
            entry = pb.method(t3["scenario"], "gapl", sens, preset="gapl", samples=size)
        tables["table3"].append({**entry, "size": size, "paper_size": paper_size})
    tables["fig3"] = [{**pb.method(s, "gapl", sens, preset="gapl", horizon=L), "length": L}
                      for s in b["fig3"]["scenarios"] for L in b["fig3"]["lengths"]]
    tables["appf"] = [{**pb.method(s, "gapl", sens, preset="gapl", weights=tuple(cfg["weight_configs"][c])),
                       "config": c, "weights": list(cfg["weight_configs"][c])}
                      for s in b["appf"]["scenarios"] for c in b["appf"]["configs"]]
    tables["table4"] = [e for e in tables["table1"] if e["scenario"] in b["table4"]["scenarios"]]
    _chain_warmups(pb.cells)
    return pb.cells, tables


def _chain_warmups(cells: dict[str, Cell]) -> None:
    """Each artifact waits for the next smaller warm-up of its (scenario, N, L) and starts from its episodes."""
    groups: dict[tuple, list[Cell]] = {}
    for c in cells.values():
        if c.kind == "artifact":
            ident = (c.meta["scenario"], c.config["env"]["vehicles_count"], c.meta["horizon"])
            groups.setdefault(ident, []).append(c)
    for group in groups.values():
        group.sort(key=lambda c: c.meta["samples"])
        for small, big in zip(group, group[1:]):
            big.deps = (*big.deps, small.key)
            big.meta["seed_chunks_from"] = small.meta["warmup"]
            big.estimate_s -= small.meta["samples"] / big.meta["samples_per_s"]  # those episodes are reused


def needed(cells: dict[str, Cell], tables: dict[str, list[dict[str, Any]]], selected: list[str]) -> list[str]:
    """Cells the selected tables read, with everything they depend on, in a runnable order."""
    want: set[str] = set()
    stack = [k for t in selected for e in tables[t] for k in (*e["evals"], *e["trains"], *e.get("scores", ()))]
    while stack:
        k = stack.pop()
        if k not in want:
            want.add(k)
            stack.extend(cells[k].deps)
    order = {"artifact": 0, "train": 1, "eval": 2, "score": 3}
    return sorted(want, key=lambda k: (order[cells[k].kind], cells[k].meta.get("samples", 0) if
                                       cells[k].kind == "artifact" else -cells[k].estimate_s, k))


def check_existing(cells: dict[str, Cell], keys: list[str]) -> None:
    """Refuse a cell directory that holds a job made with another config (before any work)."""
    from gapl.config import ConfigError

    for k in keys:
        path = cells[k].dir / "cell.json"
        if path.exists():
            old = json.loads(path.read_text())["config"]
            new = json.loads(json.dumps(cells[k].config))
            if cells[k].kind == "artifact":  # a warm-up set and a grounder: only these fields make them
                old, new = ({f: c.get(f) for f in ARTIFACT_FIELDS} for c in (old, new))
            diff = sorted(_diff_keys(old, new))
            if diff:
                legacy = [f for f in diff if f in LEGACY_VALUES]
                hint = "".join(f"; it was made before {f} existed, i.e. with {f}={LEGACY_VALUES[f]}: to reuse it add "
                               f"+budgets.<budget>.train_overrides.{f}={LEGACY_VALUES[f]}" for f in legacy)
                raise ConfigError(f"{cells[k].dir} holds cell {k} made with another config (fields {diff} differ); "
                                  f"use another runs= directory or delete that cell directory{hint}")


ARTIFACT_FIELDS = ("scenario", "env", "warmup", "grounder")
"""The recipe config fields an artifact cell (warm-up + grounder stages) depends on."""
LEGACY_VALUES = {"decision.env_reward_norm": LEGACY_ENV_REWARD_NORM}
"""Options added to the recipes since cells were first made: a cell config without the key ran as
this value. Other added keys count as null."""


def _diff_keys(a, b, prefix=""):
    """Fields whose values differ. A key that only one side has is read on the other side as its
    :data:`LEGACY_VALUES` entry, else null: a cell made before an option existed is the same job as
    one that sets the option to what those cells did."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in set(a) | set(b):
            legacy = LEGACY_VALUES.get(f"{prefix}{k}")
            yield from _diff_keys(a.get(k, legacy), b.get(k, legacy), f"{prefix}{k}.")
    elif a != b:
        yield prefix.rstrip(".")


def estimate(cells: dict[str, Cell], keys: list[str], cfg: dict[str, Any]) -> dict[str, float]:
    todo = [k for k in keys if not cells[k].done]
    serial = sum(cells[k].estimate_s for k in todo)
    speedup = cfg["estimate"]["parallel_speedup"] if cfg["workers"] > 1 else 1.0
    by_kind = {kind: sum(cells[k].estimate_s for k in todo if cells[k].kind == kind)
               for kind in ("artifact", "train", "eval", "score")}
    return {"cells": len(keys), "to_run": len(todo), "serial_s": serial, "wall_s": serial / speedup,
            **{f"{k}_s": v for k, v in by_kind.items()}}


# ------------------------------------------------------------------------------ cell workers


def _init_cell_process(threads: int) -> None:
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["PYTHONWARNINGS"] = "ignore::DeprecationWarning,ignore::FutureWarning"  # env worker processes too
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(threads)


def _seed_chunks(src: str, dst: str) -> int:
    """Copy the finished warm-up episodes of a smaller dataset into a larger one (same identity)."""
    from gapl.io import atomic_write_bytes

    src_p, dst_p = Path(src), Path(dst)
    if (dst_p / "meta.json").exists() or not (src_p / "warmup_config.json").exists():
        return 0
    ident = json.loads((src_p / "warmup_config.json").read_text())
    if (dst_p / "warmup_config.json").exists() and json.loads((dst_p / "warmup_config.json").read_text()) != ident:
        return 0
    n = 0
    for chunk in sorted((src_p / "chunks").glob("ep*.npz")):
        target = dst_p / "chunks" / chunk.name
        if not target.exists():
            atomic_write_bytes(target, chunk.read_bytes())
            n += 1
    return n


def run_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one cell in this (fresh) process; writes ``<dir>/result.json`` atomically and returns it."""
    from gapl.decision import train
    from gapl.evaluation import evaluate
    from gapl.io import atomic_write_json
    from gapl.locks import DirLock

    out = Path(spec["dir"])
    # its own lock file: a training cell's gapl_ppo.run locks the same directory as its run directory
    lock = DirLock(out, what=f"cell {spec['key']}", name=".cell.lock").acquire()
    atomic_write_json(out / "cell.json", {"key": spec["key"], "config": spec["config"], "command": spec["command"]})
    t0 = time.time()
    cfg = json.loads(json.dumps(spec["config"]))
    if spec["kind"] == "artifact":
        gp = train
        seeded = _seed_chunks(spec["meta"]["seed_chunks_from"], cfg["warmup"]["out"]) \
            if spec["meta"].get("seed_chunks_from") else 0
        data, meta = gp.stage_warmup(cfg)
        ckpt = gp.stage_grounder(cfg, data, meta)
        result = {"warmup": cfg["warmup"]["out"], "grounder": str(ckpt), "states": meta["states"],
                  "chunks_reused": seeded}
    elif spec["kind"] == "train":
        result = train.run(cfg)
        result["history"] = json.loads((out / "history.json").read_text()) if (out / "history.json").exists() else []
        result["checkpoint"] = str(out / "checkpoint.pt")
    else:
        summary = evaluate.run(cfg) if spec["kind"] == "eval" else _load_recipe("shaped_return").run(cfg)
        result = {k: summary[k] for k in ("planner", "scenario", "n_episodes", "seeds", "collision_rate",
                                          "success_rate", "per_seed", "across_seeds", "ci95", "actions",
                                          "collision_free", "provenance")}
    record = {"key": spec["key"], "kind": spec["kind"], "meta": spec["meta"], "command": spec["command"],
              "wall_s": round(time.time() - t0, 1), "finished": _dt.datetime.now().isoformat(timespec="seconds"),
              "result": result}
    atomic_write_json(out / "result.json", record)
    lock.release()
    return {"key": spec["key"], "wall_s": record["wall_s"]}


def execute(cells: dict[str, Cell], keys: list[str], cfg: dict[str, Any], log) -> dict[str, Any]:
    """Run the unfinished ``keys`` (dependencies first), ``workers`` at a time, each in a fresh process."""
    import multiprocessing as mp

    todo = [k for k in keys if not cells[k].done]
    skipped = len(keys) - len(todo)
    failed: dict[str, str] = {}
    finished: list[str] = []
    if not todo:
        return {"ran": 0, "skipped": skipped, "failed": failed}
    threads = 1 if cfg["workers"] > 1 else 2
    t0 = time.time()
    with cf.ProcessPoolExecutor(cfg["workers"], mp_context=mp.get_context("spawn"), max_tasks_per_child=1,
                                initializer=_init_cell_process, initargs=(threads,)) as pool:
        running: dict[cf.Future, str] = {}
        pending = list(todo)
        while pending or running:
            for k in list(pending):
                if len(running) >= cfg["workers"]:
                    break
                deps = cells[k].deps
                if any(d in failed for d in deps):
                    failed[k] = "a cell it needs failed"
                    pending.remove(k)
                elif all(cells[d].done for d in deps):
                    running[pool.submit(run_cell, cells[k].spec())] = k
                    pending.remove(k)
            if not running:
                break
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                k = running.pop(fut)
                try:
                    res = fut.result()
                    finished.append(k)
                    left = sum(cells[x].estimate_s for x in (*pending, *running.values()))
                    log(f"[{len(finished) + skipped}/{len(keys)}] {k}: {res['wall_s']:.0f} s (elapsed "
                        f"{(time.time() - t0) / 60:.1f} min; left: ~{left / 60:.0f} min of estimated single-cell time)",
                        flush=True)
                except Exception as err:  # keep the other cells going; report at the end
                    failed[k] = f"{type(err).__name__}: {err}"
                    log(f"FAILED {k}: {failed[k]}")
    for k in pending:
        failed.setdefault(k, "not run")
    return {"ran": len(finished), "skipped": skipped, "failed": failed, "wall_s": round(time.time() - t0, 1)}


# ------------------------------------------------------------------------------------ results


_RECOMPUTED: dict[str, dict[str, Any]] = {}


def recomputed_driving(cell: Cell) -> dict[str, Any]:
    """Per-seed means of the driving fields (:data:`DRIVING`) and the pooled action histogram of an
    evaluation cell, from its ``episodes.jsonl`` (:func:`gapl.evaluation.metrics.recompute_driving`: exact where the
    records allow, None where not); ``{}`` without the file. Cached per cell directory."""
    from gapl.evaluation.metrics import action_histogram, mean_std, recompute_driving

    key = str(cell.dir)
    if key not in _RECOMPUTED:
        path = cell.dir / "episodes.jsonl"
        if not path.exists():
            _RECOMPUTED[key] = {}
            return _RECOMPUTED[key]
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        for r in rows:
            r.setdefault("seed", cell.meta.get("seed", 0))
        rows = recompute_driving(rows, cell.meta["scenario"], env=cell.config.get("env"))
        seeds = sorted({int(r["seed"]) for r in rows})
        _RECOMPUTED[key] = {
            "per_seed": {str(s): {f: mean_std(r.get(f) for r in rows if int(r["seed"]) == s)["mean"] for f in DRIVING}
                         for s in seeds},
            "actions": action_histogram(rows)}
    return _RECOMPUTED[key]


def per_seed_values(cells: dict[str, Cell], entry: dict[str, Any], field_name: str) -> list[float]:
    """One value per seed: the mean of ``field_name`` over that seed's evaluation episodes
    (``shaped_return``: from the entry's score cells, the evaluation cells have none). A driving field
    (:data:`DRIVING`) that a cell's result lacks comes from :func:`recomputed_driving`; None where that
    cannot say either (shown as n/a)."""
    vals = []
    for k in entry.get("scores", []) if field_name == "shaped_return" else entry["evals"]:
        res = cells[k].result()
        if res is None:
            continue
        for seed, metrics in res["per_seed"].items():
            value = metrics.get(field_name)
            if value is None and field_name in DRIVING:
                value = recomputed_driving(cells[k]).get("per_seed", {}).get(seed, {}).get(field_name)
            vals.append(value)
    return vals


def pooled_actions(cells: dict[str, Cell], entry: dict[str, Any]) -> dict[str, Any] | None:
    """The action histogram pooled over the entry's evaluation cells (their results', else recomputed)."""
    total, names = None, None
    for k in entry["evals"]:
        res = cells[k].result()
        if res is None:
            continue
        hist = res.get("actions") or recomputed_driving(cells[k]).get("actions")
        if not hist or not sum(hist["counts"]):
            continue
        names = hist["names"]
        total = list(hist["counts"]) if total is None else [a + b for a, b in zip(total, hist["counts"])]
    return None if total is None else {"names": names, "counts": total}


def entry_stats(cells: dict[str, Cell], entry: dict[str, Any], metrics: dict | None = None) -> dict[str, Any]:
    """An :func:`gapl.experiments.tables.aggregate` over seeds per metric; ``entropy`` also holds the pooled action
    histogram (``actions``) and its ``modal`` action with that action's share."""
    from gapl.evaluation.metrics import modal_action
    from gapl.experiments.tables import aggregate

    stats = {m: aggregate(per_seed_values(cells, entry, spec[1])) for m, spec in (metrics or METRICS).items()}
    if "entropy" in stats:
        hist = pooled_actions(cells, entry)
        stats["entropy"]["actions"] = hist
        stats["entropy"]["modal"] = None if hist is None else modal_action(hist["counts"])
        stats["entropy"]["modal_share"] = None if hist is None else max(hist["counts"]) / sum(hist["counts"])
    return stats


def _cell_text(stat, metric, best=False) -> str:
    from gapl.experiments.tables import fmt_mean_std

    text = fmt_mean_std(stat, scale=ALL_METRICS[metric][2])
    if metric == "entropy" and stat.get("modal"):
        text += f" ({stat['modal']} {100 * stat['modal_share']:.0f} %)"
    return f"**{text}**" if best and text != "n/a" else text


def _best_in_row(stats_by_col: dict[str, dict[str, Any]], metric: str) -> str | None:
    if ALL_METRICS[metric][3] is None:  # neither direction is better (action entropy)
        return None
    vals = {c: s[metric]["mean"] for c, s in stats_by_col.items() if s[metric]["mean"] is not None}
    if not vals or (len(vals) > 1 and len(set(vals.values())) == 1):  # nothing to compare, or all equal
        return None
    pick = min if ALL_METRICS[metric][3] else max
    return pick(vals, key=vals.get)


def build_table1(cfg, cells, entries) -> tuple[str, dict[str, Any]]:
    from gapl.experiments.tables import best_baseline, fmt_p, markdown_table, welch

    labels = cfg["method_labels"]
    methods = list(dict.fromkeys(e["method"] for e in entries))
    header = ["Scenario", "Metric", *[labels[m] for m in methods], "best baseline (success, then CR)",
              "p (GAPL vs best)"]
    rows, data = [], {}
    for scenario in dict.fromkeys(e["scenario"] for e in entries):
        es = {e["method"]: e for e in entries if e["scenario"] == scenario}
        stats = {m: entry_stats(cells, e, ALL_METRICS) for m, e in es.items()}
        best = best_baseline(stats, [m for m in methods if m != "gapl"], success_key="success")
        tests = {}
        for metric, (label, fld, _scale, _low) in ALL_METRICS.items():
            tests[metric] = welch(stats["gapl"][metric]["values"], stats[best][metric]["values"]) if best else \
                {"p": None, "reason": "no baseline"}
            top = _best_in_row(stats, metric)
            rows.append([scenario if metric == "cr" else "", label,
                         *[_cell_text(stats[m][metric], metric, m == top) for m in methods],
                         labels[best] if best and metric == "cr" else "", fmt_p(tests[metric]["p"])])
        data[scenario] = {"methods": stats, "best_baseline": best, "welch": tests}
    return markdown_table(header, rows, ["l", "l", *["r"] * (len(methods) + 2)]), data


def build_table2(cfg, cells, entries):
    from gapl.experiments.tables import markdown_table

    presets = list(dict.fromkeys(e["preset"] for e in entries))
    header = ["Scenario", "Metric", *[PRESET_LABELS[p] for p in presets]]
    rows, data = [], {}
    for scenario in dict.fromkeys(e["scenario"] for e in entries):
        stats = {e["preset"]: entry_stats(cells, e) for e in entries if e["scenario"] == scenario}
        for metric, (label, *_r) in METRICS.items():
            top = _best_in_row(stats, metric)
            rows.append([scenario if metric == "cr" else "", label,
                         *[_cell_text(stats[p][metric], metric, p == top) for p in presets]])
        data[scenario] = stats
    return markdown_table(header, rows, ["l", "l", *["r"] * len(presets)]), data


def build_table3(cfg, cells, entries):
    from gapl.experiments.tables import PAPER, fmt_mean_std, markdown_table

    header = ["Warm-up samples", "paper's size", "what", *[METRICS[m][0] for m in METRICS],
              "paper ADE", "paper FDE", "paper Reward"]
    rows, data = [], {}
    for e in entries:
        stats = entry_stats(cells, e)
        what = "no grounder (preset wo_sim)" if e["size"] == 0 else "gapl"
        paper = PAPER["table3"].get(e["paper_size"], {})
        ref = [f"{paper[m][0]:.2f} ± {paper[m][1]:.2f}" if m in paper else "—" for m in ("ade", "fde", "reward")]
        rows.append([e["size"], e["paper_size"], what, *[_cell_text(stats[m], m) for m in METRICS],
                     *ref])
        data[str(e["size"])] = {"paper_size": e["paper_size"], "what": what, **stats}
    return markdown_table(header, rows), data


def build_fig3(cfg, cells, entries):
    from gapl.experiments.tables import fmt_mean_std, markdown_table

    header = ["Scenario", "L", *[METRICS[m][0] for m in METRICS]]
    rows, data = [], {}
    for e in entries:
        stats = entry_stats(cells, e)
        rows.append([e["scenario"], e["length"], *[_cell_text(stats[m], m) for m in METRICS]])
        data.setdefault(e["scenario"], {})[str(e["length"])] = stats
    return markdown_table(header, rows), data


def final_training_returns(cells, entry) -> dict[str, Any]:
    """Per seed: the env and shaped episode returns of the last training batch that ended episodes."""
    from gapl.experiments.tables import aggregate

    env, shaped = [], []
    for k in entry["trains"]:
        res = cells[k].result()
        rows = [h for h in (res or {}).get("history", []) if h.get("episode_return_env") is not None]
        if rows:
            env.append(rows[-1]["episode_return_env"])
            shaped.append(rows[-1]["episode_return_shaped"])
    return {"train_env_return": aggregate(env), "train_shaped_return": aggregate(shaped)}


def build_appf(cfg, cells, entries):
    from gapl.experiments.tables import fmt_mean_std, markdown_table

    header = ["Scenario", "scheme (w_llm, w_gro, w_env)", *[METRICS[m][0] for m in METRICS],
              "last training batch: env return", "shaped return"]
    rows, data = [], {}
    for e in entries:
        stats = {**entry_stats(cells, e), **final_training_returns(cells, e)}
        w = ", ".join(f"{x:g}" for x in e["weights"])
        rows.append([e["scenario"], f"{e['config']} ({w})",
                     *[_cell_text(stats[m], m) for m in METRICS],
                     fmt_mean_std(stats["train_env_return"]), fmt_mean_std(stats["train_shaped_return"])])
        data.setdefault(e["scenario"], {})[e["config"]] = {"weights": e["weights"], **stats}
    return markdown_table(header, rows), data


def build_table4(cfg, cells, entries):
    from gapl.experiments.tables import PAPER, aggregate, fmt_mean_std, markdown_table

    labels = cfg["method_labels"]
    header = ["Scenario", "Method", "decision time [ms/step]", "LLM prompts/step", "litellm calls/step (cache misses)",
              "training: litellm calls/step", "paper time [ms]", "paper calls/step", METRICS["cr"][0],
              METRICS["success"][0]]
    rows, data = [], {}
    for e in entries:
        stats = {f: aggregate(per_seed_values(cells, e, f))
                 for f in ("decision_ms", "llm_prompts_per_step", "llm_calls_per_step", "crashed", "success")}
        trains = [cells[k].result() for k in e["trains"] if cells[k].done]
        train_calls = aggregate(r["llm_calls_per_step_train"] for r in trains)
        hits = aggregate(r["llm_cache_hit_rate_train"] for r in trains)
        train_text = "—" if not e["trains"] else fmt_mean_std(train_calls) + (
            f" (cache hits {100 * hits['mean']:.0f} %)" if hits["mean"] is not None else "")
        paper = PAPER["table4"].get(e["scenario"], {}).get(e["method"])
        rows.append([e["scenario"], labels[e["method"]], fmt_mean_std(stats["decision_ms"], digits=1),
                     fmt_mean_std(stats["llm_prompts_per_step"]), fmt_mean_std(stats["llm_calls_per_step"]),
                     train_text,
                     f"{paper[0]:g}" if paper else "—", f"{paper[1]:g}" if paper else "—",
                     _cell_text(stats["crashed"], "cr"), _cell_text(stats["success"], "success")])
        data.setdefault(e["scenario"], {})[e["method"]] = {**stats, "train_llm_calls_per_step": train_calls,
                                                           "train_llm_cache_hit_rate": hits,
                                                           "paper": list(paper) if paper else None}
    return markdown_table(header, rows, ["l", "l", *["r"] * 8]), data


BUILDERS = {"table1": build_table1, "table2": build_table2, "table3": build_table3, "fig3": build_fig3,
            "appf": build_appf, "table4": build_table4}
TITLES = {"table1": "Table 1: comparison with baselines", "table2": "Table 2: ablations",
          "table3": "Table 3: warm-up size", "fig3": "Fig. 3: rollout length L", "appf": "Appendix F: weight schemes",
          "table4": "Table 4: computational overhead"}


def paper_comparison(table1: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Generated agree/disagree lines against the paper's Table 1, with a templated "why" to extend."""
    from gapl.experiments.tables import PAPER, confidence_interval, markdown_table

    rows, data = [], {}
    for scenario, d in table1.items():
        gapl = d["methods"]["gapl"]["cr"]
        paper_cr = PAPER["table1"].get(scenario, {}).get("gapl", {}).get("cr", (None,))[0]
        ci = confidence_interval({**gapl, "mean": gapl["mean"] * 100 if gapl["mean"] is not None else None,
                                  "std": gapl["std"] * 100 if gapl["std"] is not None else None})
        if paper_cr is None or ci is None:
            level = "n/a (fewer than 2 seeds)" if ci is None else "n/a"
        else:
            level = "agree" if ci[0] <= paper_cr <= ci[1] else "disagree"
        crs = {m: s["cr"]["mean"] for m, s in d["methods"].items() if s["cr"]["mean"] is not None}
        lowest = min(crs.values()) if crs else None
        gapl_lowest = crs.get("gapl") is not None and crs["gapl"] <= lowest
        p = d["welch"]["cr"]["p"]
        sig = "n/a" if p is None else ("agree" if (p < 0.05 and gapl_lowest) else "disagree")
        ours = "n/a" if gapl["mean"] is None else f"{100 * gapl['mean']:.2f}"
        ci_txt = "n/a" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"
        rows.append([scenario, ours, ci_txt, f"{paper_cr:.2f}" if paper_cr is not None else "—", level,
                     "yes" if gapl_lowest else "no", "agree" if gapl_lowest else "disagree", sig])
        data[scenario] = {"gapl_cr_percent": ours, "ci95": ci, "paper_cr_percent": paper_cr, "level": level,
                          "gapl_lowest_cr": gapl_lowest, "ranking": "agree" if gapl_lowest else "disagree",
                          "significance": sig}
    table = markdown_table(["Scenario", "GAPL CR [%] (ours)", "95 % CI (t, over seeds)", "paper GAPL CR [%]",
                            "level: paper inside our CI", "GAPL lowest CR here", "ranking (paper: lowest)",
                            "p < 0.05 vs best baseline (paper: yes)"], rows)
    return table, data


# ------------------------------------------------------------------------------------- plots


def _savefig(fig, path: Path) -> None:
    import io

    import matplotlib.pyplot as plt

    from gapl.io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _mean_curve(cells, train_keys, key_fn):
    """Mean over seeds of ``key_fn(history row)`` at each frame count present in every seed's history."""
    import numpy as np

    series = []
    for k in train_keys:
        res = cells[k].result()
        if res is None:
            continue
        pts = {h["frames"]: key_fn(h) for h in res.get("history", []) if key_fn(h) is not None}
        series.append(pts)
    if not series:
        return [], []
    frames = sorted(set.intersection(*[set(s) for s in series]))
    return frames, [float(np.mean([s[f] for s in series])) for f in frames]


def _crash_fraction(h):
    return h["crashes"] / h["episodes"] if h.get("episodes") else None


def plot_training_curves(cfg, cells, tables, out: Path) -> list[str]:
    """Per scenario: env episode return and crash fraction vs frames of every preset trained at the defaults."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    groups: dict[str, dict[str, list[str]]] = {}
    for t in ("table1", "table2"):
        for e in tables[t]:
            if e["trains"]:
                preset = cells[e["trains"][0]].meta["preset"]
                groups.setdefault(e["scenario"], {}).setdefault(preset, list(e["trains"]))
    for scenario, presets in groups.items():
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        drawn = False
        for preset, keys in presets.items():
            for ax, fn in zip(axes, (lambda h: h.get("episode_return_env"), _crash_fraction)):
                x, y = _mean_curve(cells, keys, fn)
                if x:
                    ax.plot(x, y, "o-", ms=3, label=f"{PRESET_LABELS[preset]} ({len(keys)} seeds)")
                    drawn = True
        if not drawn:
            plt.close(fig)
            continue
        axes[0].set_ylabel("episode env return (training batches)")
        axes[1].set_ylabel("crashed episodes / episodes")
        for ax in axes:
            ax.set_xlabel("frames")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"training curves, {scenario} (mean over seeds)", fontsize=10)
        fig.tight_layout()
        path = out / f"training_curves_{scenario}.png"
        _savefig(fig, path)
        written.append(path.name)
    return written


def plot_appf_curves(cfg, cells, entries, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(e["scenario"] for e in entries))
    if not scenarios:
        return []
    fig, axes = plt.subplots(2, len(scenarios), figsize=(4.6 * len(scenarios), 6.4), squeeze=False)
    colours = {"red": "tab:red", "green": "tab:green", "yellow": "goldenrod", "blue": "tab:blue"}
    drawn = False
    for j, s in enumerate(scenarios):
        for e in (e for e in entries if e["scenario"] == s):
            for i, key in enumerate(("episode_return_shaped", "episode_return_env")):
                x, y = _mean_curve(cells, e["trains"], lambda h, key=key: h.get(key))
                if x:
                    axes[i][j].plot(x, y, "o-", ms=3, color=colours.get(e["config"]),
                                    label=f"{e['config']} {tuple(e['weights'])}")
                    drawn = True
        axes[0][j].set_title(s, fontsize=10)
        axes[0][j].set_ylabel("shaped episode return")
        axes[1][j].set_ylabel("env episode return")
        for i in range(2):
            axes[i][j].set_xlabel("frames")
            axes[i][j].grid(alpha=0.3)
        axes[0][j].legend(fontsize=7)
    if not drawn:
        plt.close(fig)
        return []
    fig.suptitle("Appendix F: training curves under the four weight schemes (mean over seeds)", fontsize=10)
    fig.tight_layout()
    _savefig(fig, out / "appf_training_curves.png")
    return ["appf_training_curves.png"]


def plot_fig3(cfg, data: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not data:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for scenario, by_len in data.items():
        ls = sorted(int(x) for x in by_len)
        for ax, metric in zip(axes, ("cr", "reward")):
            m = [by_len[str(L)][metric]["mean"] for L in ls]
            if any(v is None for v in m):
                continue
            sd = [by_len[str(L)][metric]["std"] or 0.0 for L in ls]
            scale = METRICS[metric][2]
            ax.errorbar(ls, [v * scale for v in m], yerr=[v * scale for v in sd], marker="o", capsize=3,
                        label=scenario)
    axes[0].set_ylabel("collision rate [%]")
    axes[1].set_ylabel("env return")
    for ax in axes:
        ax.set_xlabel("rollout length L")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 3: GAPL vs rollout length L (mean ± std over seeds)", fontsize=10)
    fig.tight_layout()
    _savefig(fig, out / "fig3_rollout_length.png")
    return ["fig3_rollout_length.png"]


def _first_episode(cell: Cell) -> dict[str, Any] | None:
    path = cell.dir / "episodes.jsonl"
    if not path.exists():
        return None
    with path.open() as f:
        line = f.readline()
    return json.loads(line) if line.strip() else None


def plot_case_study(cfg, cells, table1_entries, out: Path) -> list[str]:
    """Fig. 4-like: executed vs target trajectory of one episode (first seed, episode 0) per method,
    with the positions at T = 1, 2, 3 s marked; all methods start from the same state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = cfg["method_labels"]
    t1_scen = list(dict.fromkeys(e["scenario"] for e in table1_entries))
    scenarios = [s for s in cfg["case_study"]["scenarios"] if s in t1_scen] or t1_scen[:1]
    methods = [m for m in cfg["case_study"]["methods"] if any(e["method"] == m for e in table1_entries)]
    if not scenarios or not methods:
        return []
    fig, axes = plt.subplots(len(scenarios), len(methods), figsize=(3.8 * len(methods), 3.8 * len(scenarios)),
                             squeeze=False)
    drawn = False
    for i, s in enumerate(scenarios):
        for j, m in enumerate(methods):
            ax = axes[i][j]
            entry = next(e for e in table1_entries if e["scenario"] == s and e["method"] == m)
            rec = _first_episode(cells[entry["evals"][0]])
            ax.set_title(f"{s}: {labels[m]}", fontsize=9)
            if rec is None:
                ax.text(0.5, 0.5, "not evaluated yet", ha="center", transform=ax.transAxes)
                continue
            traj, tgt = np.asarray(rec["trajectory"]), np.asarray(rec["target"])
            ax.plot(tgt[:, 0], tgt[:, 1], "-", color="k", lw=1.2, label="target")
            ax.plot(traj[:, 0], traj[:, 1], "-", color="tab:red", lw=1.5, label="executed")
            for t in (1, 2, 3):
                if t < len(traj):
                    ax.plot(*traj[t], "o", color="tab:red", ms=5)
                    ax.plot(*tgt[t], "o", color="k", ms=4, mfc="none")
                    ax.annotate(f"T={t}s", traj[t], fontsize=7, xytext=(3, 3), textcoords="offset points")
            ax.plot(*traj[0], "s", color="tab:blue", ms=6, label="start")
            end = "collision" if rec["crashed"] else "no collision"
            ax.set_xlabel(f"x [m]   (ADE {rec['ade']:.1f} m, FDE {rec['fde']:.1f} m, {rec['steps']} steps, {end})",
                          fontsize=8)
            ax.invert_yaxis()
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            drawn = True
    if not drawn:
        plt.close(fig)
        return []
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Case study (Fig. 4-like): seed 0, episode 0, identical initial state per scenario", fontsize=10)
    fig.tight_layout()
    _savefig(fig, out / "case_study.png")
    return ["case_study.png"]


# ------------------------------------------------------------------------------------- report


def machine() -> str:
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{model or platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            "no GPU used")


def budget_table(cfg: dict[str, Any]) -> str:
    from gapl.experiments.tables import markdown_table

    b, p = cfg["budgets"][cfg["budget"]], cfg["budgets"]["paper"]
    rows = [["seeds (Tables 1, 2, 4)", len(b["seeds"]), len(p["seeds"])],
            ["seeds (Table 3, Fig. 3, App. F)", len(b["sensitivity_seeds"]), len(p["sensitivity_seeds"])], ["PPO frames per training run", b["frames"], p["frames"]],
            ["parallel envs per training run", b["num_envs"], p["num_envs"]],
            ["evaluation episodes per seed", b["eval_episodes"], p["eval_episodes"]],
            ["evaluation step cap", b["eval_max_steps"] or "none", p["eval_max_steps"] or "none"],
            ["warm-up samples (Table 1)", b["warmup_samples"], p["warmup_samples"]],
            ["vehicles observed N", b["vehicles_count"], p["vehicles_count"]],
            ["grounder max epochs / patience", f"{b['grounder']['max_epochs']} / {b['grounder']['patience']}",
             f"{p['grounder']['max_epochs']} / {p['grounder']['patience']}"]]
    for t, k in (("table1", "scenarios"), ("table1", "methods"), ("table2", "scenarios"), ("table3", "sizes"),
                 ("fig3", "scenarios"), ("fig3", "lengths"), ("appf", "scenarios"), ("table4", "scenarios")):
        rows.append([f"{t}.{k}", ", ".join(map(str, b[t][k])), ", ".join(map(str, p[t][k]))])
    if b["train_overrides"]:
        rows.append(["other training overrides", ", ".join(f"{k}={v}" for k, v in b["train_overrides"].items()), "—"])
    return markdown_table(["", f"this budget ({cfg['budget']})", "paper budget"], rows, ["l", "r", "r"])


WHY_TEMPLATE = (
    "*Why:* the known "
    "differences from the paper's setup are the LLM backend (`{backend}`: a rule-based estimator, not a "
    "language model, unless `llm.model` names one), the training budget ({frames} PPO frames, {seeds} seeds, "
    "{episodes} evaluation episodes per seed), the target trajectory that ADE/FDE measure (ours: the route "
    "centreline at the scenario's reference speed, `docs/metrics.md`; the paper does not define its own), "
    "the Reward row (ours: env return; the paper's Reward is its shaped reward, our shaped-return row, "
    "scored under our GAPL runs' reward) and the baselines, which are "
    "re-implementations (`docs/baselines.md`). Which of these explains a disagreement is read from the "
    "episodes themselves (the actions each policy takes) and written up by hand in `docs/paper_tables.md`.")


def write_report(cfg, cells, tables, selected, run_info, out: Path) -> dict[str, Any]:
    from gapl.io import atomic_write_bytes, atomic_write_json, package_versions
    from gapl.llm.evaluator import LLMConfig

    b = cfg["budgets"][cfg["budget"]]
    backend = LLMConfig(model=cfg["llm"]["model"]).backend
    md = [f"# The paper's tables, regenerated ({cfg['budget']} budget)", "",
          f"* command: `{run_info['command']}`",
          f"* LLM backend: {backend}",
          f"* machine: {machine()}",
          f"* date: {run_info['date']}",
          f"* wall time of this invocation: {run_info['wall_s'] / 60:.1f} min ({run_info['ran']} cells run, "
          f"{run_info['skipped']} reused from `{cfg['runs']}`); sum of all cells' own wall times: "
          f"{run_info['cells_wall_s'] / 60:.1f} min",
          "* every number: mean ± sample std (ddof 1) over seeds; a seed's value is the mean over its "
          f"{b['eval_episodes']} evaluation episodes (`recipes/evaluate.py`, deterministic, the same episodes for "
          "every method). CR in % of episodes; Success in % of episodes that reach the scenario's goal without "
          "a collision; Progress [m] along the ego's route; Speed [m/s] distance over time; action entropy in bits "
          "(0: one action at every step) with the modal action's share of all steps (`docs/metrics.md`); "
          "ADE/FDE against the route-centreline target (`docs/metrics.md`); "
          "Reward = highway-env's env return; Table 1's shaped return is the paper's Reward, under the same-seed GAPL "
          "run's reward (`docs/metrics.md`). Bold: best in the row.",
          "", "## What this budget shrinks", "", budget_table(cfg), ""]
    results: dict[str, Any] = {"budget": cfg["budget"], "command": run_info["command"], "llm_backend": backend,
                               "machine": machine(), "date": run_info["date"], "run": run_info,
                               "config": {k: cfg[k] for k in ("horizon", "workers", "llm")},
                               "budget_config": b, "tables": {}, "incomplete": {}, "plots": []}
    for t in TABLES:
        entries = tables[t]
        md += [f"## {TITLES[t]}", ""]
        keys = {k for e in entries for k in (*e["evals"], *e["trains"])}
        n_done = sum(cells[k].done for k in keys)
        if not entries or n_done < len(keys):
            hint = f"`python recipes/paper_tables.py budget={cfg['budget']} tables=[{t}]`"
            md += [f"Not generated yet: {n_done} of {len(keys)} cells finished; run {hint}.", ""]
            results["incomplete"][t] = {"cells": len(keys), "done": n_done}
            continue
        text, data = BUILDERS[t](cfg, cells, entries)
        results["tables"][t] = data
        md += [text, ""]
        if t == "table1":
            scores = [k for e in entries for k in e.get("scores", ())]
            md += ["p: two-sided Welch's t-test of GAPL's per-seed values against the best baseline's (highest "
                   "success rate, ties: lowest collision rate, then highest return), one per metric; n/a with fewer "
                   "than 2 seeds or both stds 0. Success, progress, speed and the action entropy with the modal "
                   "action (share of all evaluation steps) are defined in `docs/metrics.md`; cells evaluated "
                   "before they existed show them recomputed from their episodes where the records allow, else "
                   "n/a.", "",
                   "Shaped return: every method's evaluation episodes replayed through the GAPL run of the same "
                   "scenario and seed (its LLM, grounder, frozen distiller and Nor(r_env), weights (w_llm, w_gro, "
                   "w_env)) and its shaped reward summed (`recipes/shaped_return.py`, `docs/metrics.md`). It is the "
                   "quantity GAPL's policy was trained to maximise, so it favours GAPL (as far as a short run got "
                   "near that maximum). "
                   f"{sum(cells[k].done for k in scores)} of {len(scores)} score cells finished.", ""]
        if t == "table3":
            md += ["Size 0 has no grounder, so it is the `wo_sim` preset (the utility psi on the LLM's effects); "
                   "psi's normalisation statistics still come from the Table 1 warm-up set, as in "
                   "`recipes/gapl_ppo.py`. The other sizes are the paper's scaled by this budget "
                   "(paper's size in the second column).", ""]
        if t == "table4":
            md += [f"Ours: {machine()}; LLM backend {backend}. Paper: {_paper_machine()}. `LLM prompts/step`: "
                   "prompts a planner evaluated per decision (the paper's \"calls\", cache hits included); "
                   "`litellm calls/step`: requests actually sent (0 on a cache hit), so it depends on the state of "
                   f"`{cfg['llm']['cache_path']}`. GAPL's trained policy asks no LLM when it acts (the LLM shapes the "
                   "reward in training only: last column); rollout simulates every candidate (top-k = 3) for L "
                   "steps.", ""]
    if "table1" in results["tables"]:
        table, comp = paper_comparison(results["tables"]["table1"])
        results["paper_comparison"] = comp
        md += ["## Compared with the paper's Table 1", "",
               "The paper reports GAPL collision rates of 2.18 / 2.72 / 4.74 / 5.18 % (highway / merge / "
               "roundabout / intersection), the lowest of all methods, with p < 0.05 against its best baseline "
               "(LLMCWM). Generated from this run:", "", table, "",
               WHY_TEMPLATE.format(backend=backend, frames=b["frames"], seeds=len(b["seeds"]),
                                   episodes=b["eval_episodes"]), ""]
    out.mkdir(parents=True, exist_ok=True)
    plots = plot_training_curves(cfg, cells, tables, out)
    if "fig3" in results["tables"]:
        plots += plot_fig3(cfg, results["tables"]["fig3"], out)
    if "appf" in results["tables"]:
        plots += plot_appf_curves(cfg, cells, tables["appf"], out)
    if "table1" in results["tables"]:
        plots += plot_case_study(cfg, cells, tables["table1"], out)
    results["plots"] = plots
    md += ["## Figures", ""] + [f"![{p}]({p})" for p in plots] + [""]
    md += ["## Cells", "", f"{len(cells)} cells in `{cfg['runs']}`; each directory holds `cell.json` (config, "
           "command) and `result.json`. Commands of the Table 1 GAPL cells of the first seed:", ""]
    for e in tables["table1"]:
        if e["method"] == "gapl":
            md += [f"* `{cells[e['trains'][0]].command()}`", f"* `{cells[e['evals'][0]].command()}`"]
    results["cells"] = {k: {"kind": c.kind, "dir": str(c.dir), "done": c.done, "command": c.command()}
                        for k, c in cells.items()}
    results["versions"] = package_versions()
    atomic_write_bytes(out / "tables.md", ("\n".join(md) + "\n").encode())
    atomic_write_json(out / "results.json", results)
    return results


def _paper_machine() -> str:
    from gapl.experiments.tables import PAPER

    return PAPER["table4_machine"]


# ---------------------------------------------------------------------------------------- main


def run(cfg: dict[str, Any], command: str | None = None) -> dict[str, Any]:
    """Plan, validate, run the unfinished cells of the selected tables, write the report."""
    t0 = time.time()
    validate(cfg)
    selected = selected_tables(cfg)
    cells, tables = make_plan(cfg)
    keys = needed(cells, tables, selected)
    check_existing(cells, keys)
    log = print if cfg["progress"] else (lambda *_a, **_k: None)
    est = estimate(cells, keys, cfg)
    print(f"paper_tables budget={cfg['budget']} tables={selected}: {est['cells']} cells, {est['to_run']} to run "
          f"(estimated {est['serial_s'] / 60:.0f} min of single-cell time: warm-up/grounder "
          f"{est['artifact_s'] / 60:.0f}, training {est['train_s'] / 60:.0f}, evaluation {est['eval_s'] / 60:.0f}, "
          f"shaped-return scoring {est['score_s'] / 60:.0f}; "
          f"~{est['wall_s'] / 60:.0f} min wall with workers={cfg['workers']})", flush=True)
    if cfg["dry_run"]:
        for k in keys:
            c = cells[k]
            print(f"  {'done' if c.done else 'todo'} {k} ~{c.estimate_s / 60:.1f} min: {c.command()}")
        return {"estimate": est, "cells": keys}
    if cfg["report_only"]:  # tables from the cells finished so far; unfinished ones are reported missing
        status = {"ran": 0, "skipped": sum(cells[k].done for k in keys), "failed": {}}
    else:
        status = execute(cells, keys, cfg, log)
    cells_wall = sum(json.loads(c.result_path.read_text())["wall_s"] for c in cells.values() if c.done)
    run_info = {"command": command or f"python recipes/paper_tables.py budget={cfg['budget']}",
                "date": _dt.datetime.now().isoformat(timespec="seconds"), "wall_s": round(time.time() - t0, 1),
                "ran": status["ran"], "skipped": status["skipped"], "failed": status["failed"],
                "cells_wall_s": round(cells_wall, 1), "estimate": est, "tables": selected}
    results = write_report(cfg, cells, tables, selected, run_info, Path(cfg["out"]))
    print(f"wrote {Path(cfg['out']) / 'tables.md'} and results.json ({run_info['wall_s']:.0f} s; "
          f"{status['ran']} cells run, {status['skipped']} skipped)")
    if status["failed"]:
        raise RuntimeError("cells failed: " + "; ".join(f"{k}: {v}" for k, v in status["failed"].items()))
    return {"run": run_info, "incomplete": results["incomplete"], "tables": sorted(results["tables"])}


@hydra.main(version_base=None, config_path="config", config_name="paper_tables")
def main(cfg: DictConfig) -> None:
    from gapl.config import ConfigError

    values = OmegaConf.to_container(cfg, resolve=True)
    command = "python recipes/paper_tables.py" + "".join(f" {a}" for a in sys.argv[1:])
    try:
        run(values, command)
    except (ConfigError, FileNotFoundError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
