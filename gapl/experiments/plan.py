"""The plan of the paper's tables (``recipes/paper_tables.py``): the job's config, its cells and their order.

* :func:`validate` checks every field of ``recipes/config/paper_tables.yaml`` (names and allowed
  values, before any work) and returns the selected budget; :func:`selected_tables`.
* :class:`Cell`: one unit of work, a directory under ``runs`` with a ``result.json`` written when it
  finishes; ``artifact`` (warm-up data and grounder of one (scenario, N, L, samples)), ``train``
  (one main-job run), ``eval`` (one planner on one evaluation seed), ``score`` (shaped return of an
  evaluation cell's episodes under a GAPL run's reward).
* :class:`PlanBuilder` and :func:`make_plan`: every table's cells, one cell per distinct job (cells
  shared by several tables are one cell); a larger warm-up of the same scenario, L and env grid starts
  from the smaller one's episodes (episode ``e`` depends only on the seed and ``e``, so it is a prefix).
  The environment-sensitivity table (``envsens``, :meth:`PlanBuilder.env_sensitivity`) evaluates with
  ``env_shift=true`` on each cell of a lanes x density grid, reusing Table 1's runs and grounder, plus
  runs trained over the grid (``env.grid``).
* :func:`needed` (the cells the selected tables read, dependencies first), :func:`check_existing`
  (refuse a cell directory made with another config), :func:`estimate` (the time model) and
  :func:`estimate_on_cluster` (the same cells on ``cluster.nodes`` machines).
* :func:`compose`: the resolved config a recipe's command line would run (reads its Hydra YAML).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from gapl.config import ConfigError, check_choice, check_float, check_int, check_keys, load_recipe_config
from gapl.decision.pipeline import LEGACY_ENV_REWARD_NORM, PRESETS
from gapl.experiments.ray_cluster import ClusterConfig, cluster_estimate
from gapl.llm.evaluator import LLMConfig

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = ROOT / "recipes" / "config"
TABLES = ("table1", "table2", "table3", "fig3", "appf", "table4", "envsens")
"""The tables and figures ``tables=`` selects from (``all``: every one)."""
BUDGETS = ("tiny", "small", "paper")
"""The ``budget=`` values; each is a section of ``budgets`` in the YAML with every :data:`BUDGET_KEYS` key."""
TOP_KEYS = ("budget", "tables", "out", "runs", "artifacts", "workers", "retries", "cluster", "horizon", "dry_run",
            "report_only", "progress", "llm", "method_labels", "weight_configs", "case_study", "estimate", "budgets")
BUDGET_KEYS = ("seeds", "sensitivity_seeds", "frames", "frames_per_batch", "num_envs", "eval_episodes",
               "eval_max_steps", "warmup_samples", "vehicles_count", "grounder", "train_overrides", "table1", "table2",
               "table3", "fig3", "appf", "table4", "envsens")
ENVSENS_KEYS = ("scenario", "seeds", "eval_episodes", "methods", "grid_methods", "grid")
"""Keys of a budget's ``envsens`` section (the environment-sensitivity table, :func:`validate_envsens`)."""
ESTIMATE_KEYS = ("train_frames_per_s", "warmup_samples_per_s", "env_steps_per_s", "episode_steps", "cell_start_s",
                 "grounder_s", "parallel_speedup", "score_steps_per_s")
TRAINED = {"gapl": "gapl", "ppo": "wo_distiller"}
"""Table 1's trained methods -> their training preset (the other methods are planners, not trained)."""


@functools.cache
def _recipe_base(recipe: str):
    """``recipes/config/<recipe>.yaml`` as Hydra composes it without overrides, ``hydra:`` removed, struct
    mode on (unknown keys are errors); read once per process (every cell of a plan starts from it)."""
    base = load_recipe_config(CONFIG_DIR / f"{recipe}.yaml")
    base.pop("hydra", None)
    OmegaConf.set_struct(base, True)
    return base


def compose(recipe: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The resolved config ``python recipes/<recipe>.py k=v ...`` would run: the recipe's YAML with the
    schema of its ``defaults:`` list (:func:`gapl.config.load_recipe_config`), then ``overrides``."""
    base = copy.deepcopy(_recipe_base(recipe))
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
    from gapl.envs import SCENARIOS
    from gapl.evaluation.planners import PLANNERS

    check_keys("config", cfg, TOP_KEYS)
    check_choice("budget", cfg["budget"], BUDGETS)
    tables = selected_tables(cfg)
    for t in tables:
        check_choice("tables[]", t, TABLES)
    check_int("workers", cfg["workers"], min_value=1, max_value=16)
    check_int("retries", cfg["retries"], min_value=0, max_value=10)
    ClusterConfig.from_dict(cfg.get("cluster"))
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
    if "blue" not in cfg["weight_configs"]:
        raise ConfigError(f"weight_configs lacks 'blue' (the weights of every table but Appendix F); "
                          f"given keys: {sorted(cfg['weight_configs'])}")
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
    validate_envsens(b, p)
    return b


def validate_envsens(b: dict[str, Any], p: str) -> None:
    """The budget ``p``'s ``envsens`` section: ``scenario`` (highway: the grid knobs exist there only),
    ``seeds`` (training and evaluation seeds), ``eval_episodes`` per seed and cell, ``methods`` (trained
    at the tables' configuration, or planners: :data:`gapl.experiments.env_sensitivity.METHODS`),
    ``grid_methods`` (trained over ``grid``: keys of :data:`TRAINED`) and ``grid`` (the cells,
    :class:`gapl.envs.grid.EnvGrid`)."""
    from gapl.envs.grid import EnvGrid
    from gapl.experiments.env_sensitivity import METHODS

    e, q = b["envsens"], f"{p}.envsens"
    check_keys(q, e, ENVSENS_KEYS)
    missing = sorted(set(ENVSENS_KEYS) - set(e))
    if missing:
        raise ConfigError(f"{q} lacks {missing}; it sets {list(ENVSENS_KEYS)}")
    check_choice(f"{q}.scenario", e["scenario"], ("highway",))
    seeds = e["seeds"]
    if not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"{q}.seeds={seeds!r} must be a non-empty list of distinct integers, e.g. [0]")
    for s in seeds:
        check_int(f"{q}.seeds[]", s, min_value=0)
    check_int(f"{q}.eval_episodes", e["eval_episodes"], min_value=1)
    for key, allowed in (("methods", METHODS), ("grid_methods", TRAINED)):
        if not isinstance(e[key], list):
            raise ConfigError(f"{q}.{key}={e[key]!r} must be a list of {list(allowed)}")
        for m in e[key]:
            check_choice(f"{q}.{key}[]", m, allowed)
    if not e["methods"] and not e["grid_methods"]:
        raise ConfigError(f"{q}.methods and {q}.grid_methods are both empty; allowed values: {list(METHODS)} "
                          f"and {list(TRAINED)}")
    EnvGrid.from_mapping(e["grid"], e["scenario"], vehicles_count=b["vehicles_count"], field=f"{q}.grid")


def selected_tables(cfg: dict[str, Any]) -> list[str]:
    """The tables ``tables=`` selects (``all``, one name or a list)."""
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
        """The ``result`` of ``result.json`` (None while the cell is unfinished)."""
        return json.loads(self.result_path.read_text())["result"] if self.done else None

    def command(self) -> str:
        """The equivalent command line of this cell (:func:`cli`)."""
        if self.kind == "artifact":
            return cli("gapl_ppo", self.overrides) + "  # warm-up and grounder stages only"
        return cli(self.recipe, self.overrides)

    def spec(self) -> dict[str, Any]:
        """What a worker process needs (picklable)."""
        return {"key": self.key, "kind": self.kind, "dir": str(self.dir), "recipe": self.recipe,
                "config": self.config, "meta": self.meta, "command": self.command()}


def _wtag(w) -> str:
    """``(0.3, 0.6, 0.1)`` -> ``wt0.3_0.6_0.1`` (the weights part of a training cell's name)."""
    return "wt" + "_".join(f"{x:g}" for x in w)


def _gridtag(grid: dict[str, list] | None) -> str:
    """``{"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]}`` -> ``-gridl2.3.4d2.3`` (the grid part of an
    artifact's and a training cell's name; ``""`` without a grid)."""
    if not grid:
        return ""
    short = {"lanes_count": "l", "vehicles_density": "d"}
    return "-grid" + "".join(short.get(k, k) + ".".join(f"{v:g}" for v in vals) for k, vals in grid.items())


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
        self.default_w = tuple(cfg["weight_configs"]["blue"])  # the paper's best scheme: every table but App. F

    # ---------------------------------------------------------------- job configs

    def _artifact_paths(self, scenario, samples, horizon, grid=None) -> tuple[Path, Path]:
        g = self.b["grounder"]
        stem = f"{scenario}-n{self.n}-L{horizon}-w{samples}{_gridtag(grid)}"
        return self.art / "warmup" / stem, self.art / "grounder" / f"{stem}-e{g['max_epochs']}p{g['patience']}"

    def _train_overrides(self, scenario, preset, seed, samples, horizon, weights, out, grid=None) -> dict[str, Any]:
        wu, gr = self._artifact_paths(scenario, samples, horizon, grid)
        b = self.b
        o = {"scenario": scenario, "preset": preset, "seed": seed, "out": str(out), "resume": True, "progress": False,
             "env.vehicles_count": self.n, "warmup.samples": samples, "warmup.horizon": horizon,
             "warmup.workers": 1 if self.cfg["workers"] > 1 else 2, "warmup.out": str(wu), "grounder.out": str(gr),
             "grounder.max_epochs": b["grounder"]["max_epochs"], "grounder.patience": b["grounder"]["patience"],
             "llm.model": self.cfg["llm"]["model"], "llm.cache_path": self.cfg["llm"]["cache_path"],
             "decision.w_llm": weights[0], "decision.w_gro": weights[1], "decision.w_env": weights[2],
             "ppo.num_envs": b["num_envs"], "ppo.total_frames": b["frames"],
             "ppo.frames_per_batch": b["frames_per_batch"], "eval.episodes": 1}
        if grid:  # trained over a grid: the warm-up, grounder and training episodes drawn over it
            o["env.grid"] = {k: list(v) for k, v in grid.items()}
        o.update(flatten(b["train_overrides"]))
        return o

    def _eval_steps(self, scenario: str, episodes: int | None = None) -> int:
        """Decision steps of one evaluation cell of ``episodes`` episodes (default the budget's; for the time
        estimate)."""
        episodes = self.b["eval_episodes"] if episodes is None else episodes
        return episodes * min(self.est["episode_steps"][scenario], self.b["eval_max_steps"] or 10**9)

    def _add(self, cell: Cell) -> Cell:
        old = self.cells.get(cell.key)
        if old is None:
            self.cells[cell.key] = cell
            return cell
        return old

    # ---------------------------------------------------------------- cells

    def artifact(self, scenario: str, samples: int, horizon: int, grid: dict | None = None) -> Cell:
        wu, gr = self._artifact_paths(scenario, samples, horizon, grid)
        key = f"artifact/{wu.name}-e{self.b['grounder']['max_epochs']}p{self.b['grounder']['patience']}"
        if key in self.cells:
            return self.cells[key]
        o = self._train_overrides(scenario, "gapl", 0, samples, horizon, self.default_w, self.runs / "artifacts",
                                  grid)
        o["warmup.workers"] = 2  # artifacts are built before most training cells: both cores
        rate = self.est["warmup_samples_per_s"][scenario] * 10.0 / horizon
        cell = Cell(key, "artifact", self.runs / "cells" / key, "gapl_ppo", o, compose("gapl_ppo", o),
                    meta={"scenario": scenario, "samples": samples, "horizon": horizon, "warmup": str(wu),
                          "grounder": str(gr / "grounder.pt"), "samples_per_s": rate},
                    estimate_s=self.est["cell_start_s"] + samples / rate + self.est["grounder_s"])
        return self._add(cell)

    def train(self, scenario: str, preset: str, seed: int, samples: int | None = None, horizon: int | None = None,
              weights: tuple[float, float, float] | None = None, grid: dict | None = None) -> Cell:
        """The training cell of ``preset`` (``grid``: trained over that env grid, with a warm-up and grounder
        drawn over it)."""
        samples = self.b["warmup_samples"] if samples is None else samples
        horizon = self.cfg["horizon"] if horizon is None else horizon
        weights = tuple(weights or self.default_w)
        shapes = PRESETS[preset].shapes_reward  # plain PPO: no reward stages, the weights do not matter
        name = f"{preset}-w{samples}-L{horizon}" + (f"-{_wtag(weights)}" if shapes else "") + _gridtag(grid)
        key = f"train/{scenario}/{name}-s{seed}"
        if key in self.cells:
            return self.cells[key]
        art = self.artifact(scenario, samples, horizon, grid)
        out = self.runs / key
        o = self._train_overrides(scenario, preset, seed, samples, horizon, weights, out, grid)
        fps = self.est["train_frames_per_s"][scenario] * (1.0 if shapes else 1.2)
        cell = Cell(key, "train", out, "gapl_ppo", o, compose("gapl_ppo", o), deps=(art.key,),
                    meta={"scenario": scenario, "preset": preset, "seed": seed, "samples": samples,
                          "horizon": horizon, "weights": list(weights), "name": name,
                          **({"grid": {k: list(v) for k, v in grid.items()}} if grid else {})},
                    estimate_s=self.est["cell_start_s"] + self.b["frames"] / fps)
        return self._add(cell)

    def evaluation(self, scenario: str, planner: str, seed: int, train: Cell | None = None,
                   cell: dict[str, Any] | None = None, episodes: int | None = None) -> Cell:
        """The evaluation cell of ``planner`` (``train``: its training cell) on ``seed``; ``cell``: on that env
        grid cell's knobs with ``env_shift=true`` (the environment-sensitivity table), ``episodes`` per seed
        (default the budget's ``eval_episodes``)."""
        from gapl.evaluation.planners import NEEDS_GROUNDER

        b = self.b
        where = f"envsens/{_cell_dir(cell)}/" if cell is not None else ""
        if train is not None:
            key = f"eval/{scenario}/{where}{train.meta['name']}-s{seed}"
            horizon = train.meta["horizon"]
        else:
            key = f"eval/{scenario}/{where}{planner}-s{seed}"
            horizon = self.cfg["horizon"]
        if key in self.cells:
            return self.cells[key]
        grounder = str(self._artifact_paths(scenario, b["warmup_samples"], self.cfg["horizon"])[1] / "grounder.pt")
        out = self.runs / key
        o = {"planner": planner, "scenario": scenario, "episodes": episodes or b["eval_episodes"], "seeds": [seed],
             "workers": 1, "max_steps": b["eval_max_steps"], "grounder": grounder, "env.vehicles_count": self.n,
             "planner_options.horizon": horizon, "llm.model": self.cfg["llm"]["model"],
             "llm.cache_path": self.cfg["llm"]["cache_path"], "out": str(out), "progress": False}
        if cell is not None:
            o.update({"env.knobs": dict(cell), "env_shift": True})
        deps: tuple[str, ...] = ()
        if train is not None:
            o["checkpoint"] = str(train.dir / "checkpoint.pt")
            deps = (train.key,)
        elif planner in NEEDS_GROUNDER:
            deps = (self.artifact(scenario, b["warmup_samples"], self.cfg["horizon"]).key,)
        steps = self._eval_steps(scenario, o["episodes"])
        per_step = 1.0 / self.est["env_steps_per_s"][scenario]
        if planner == "rollout":
            per_step *= 1 + 3 * horizon  # top_k = 3 candidates simulated for L steps each
        cell = Cell(key, "eval", out, "evaluate", o, compose("evaluate", o), deps=deps,
                    meta={"scenario": scenario, "planner": planner, "seed": seed,
                          "train": train.key if train is not None else None,
                          **({"env_cell": dict(cell)} if cell is not None else {})},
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

    def env_sensitivity(self) -> list[dict[str, Any]]:
        """The environment-sensitivity table's entries (budget section ``envsens``), one per (method, grid cell):
        ``{"scenario", "method", "cell", "evals", "trains"}``. ``methods`` trained at the tables' configuration
        reuse the Table 1 / Table 2 training cells (``gapl``: preset gapl, ``ppo``: wo_distiller) and planners the
        Table 1 grounder; ``grid_methods`` are trained over ``grid`` (method ``<name>_grid``, own warm-up and
        grounder drawn over it). Every method is evaluated on every cell with ``env_shift=true``."""
        from gapl.envs.grid import EnvGrid

        e = self.b["envsens"]
        scenario = e["scenario"]
        cells = EnvGrid.from_mapping(e["grid"], scenario, vehicles_count=self.n).cells()
        rows = [(m, None) for m in e["methods"]] + [(m, e["grid"]) for m in e["grid_methods"]]
        entries = []
        for method, grid in rows:
            for cell in cells:
                evals, trains = [], []
                for seed in e["seeds"]:
                    if method in TRAINED:
                        t = self.train(scenario, TRAINED[method], seed, grid=grid)
                        trains.append(t.key)
                        planner = "gapl" if TRAINED[method] == "gapl" else "ppo"
                        evals.append(self.evaluation(scenario, planner, seed, t, cell=cell,
                                                     episodes=e["eval_episodes"]).key)
                    else:
                        evals.append(self.evaluation(scenario, method, seed, cell=cell,
                                                     episodes=e["eval_episodes"]).key)
                entries.append({"scenario": scenario, "method": method + ("_grid" if grid else ""), "cell": cell,
                                "evals": evals, "trains": trains})
        return entries


def _cell_dir(cell: dict[str, Any]) -> str:
    """An env grid cell's directory name (:func:`gapl.experiments.env_sensitivity.cell_dir`)."""
    from gapl.experiments.env_sensitivity import cell_dir

    return cell_dir(cell)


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
    tables["envsens"] = pb.env_sensitivity()
    _chain_warmups(pb.cells)
    return pb.cells, tables


def _chain_warmups(cells: dict[str, Cell]) -> None:
    """Each artifact waits for the next smaller warm-up of its (scenario, N, L) and starts from its episodes."""
    groups: dict[tuple, list[Cell]] = {}
    for c in cells.values():
        if c.kind == "artifact":
            ident = (c.meta["scenario"], c.config["env"]["vehicles_count"], c.meta["horizon"],
                     json.dumps(c.config["env"].get("grid"), sort_keys=True))  # a grid's warm-up draws other cells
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
    for k in keys:
        path = cells[k].dir / "cell.json"
        if path.exists():
            old = json.loads(path.read_text())["config"]
            new = json.loads(json.dumps(cells[k].config))
            if cells[k].kind == "artifact":  # a warm-up set and a grounder: only these fields make them
                old, new = ({f: c.get(f) for f in ARTIFACT_FIELDS} for c in (old, new))
            diff = sorted(_diff_keys(old, new))
            if diff:
                legacy = [f for f in diff if f in LEGACY_VALUES and not _has_field(old, f)]
                hint = "".join(f"; it was made before {f} existed, i.e. with {f}={LEGACY_VALUES[f]}: to reuse it add "
                               f"+budgets.<budget>.train_overrides.{f}={LEGACY_VALUES[f]}" for f in legacy)
                raise ConfigError(f"{cells[k].dir} holds cell {k} made with another config (fields {diff} differ); "
                                  f"use another runs= directory or delete that cell directory{hint}")


ARTIFACT_FIELDS = ("scenario", "env", "warmup", "grounder")
"""The recipe config fields an artifact cell (warm-up + grounder stages) depends on."""
LEGACY_VALUES = {"decision.env_reward_norm": LEGACY_ENV_REWARD_NORM, "env_shift": False,
                 **{f"llm.{k}": v for k, v in dataclasses.asdict(LLMConfig()).items()}}
"""Options added to the recipes since cells were first made: a cell config without the key ran as
this value (``llm.*``: :class:`gapl.llm.evaluator.LLMConfig`'s defaults, which the jobs fill in for
a field their ``llm`` section lacks; ``env_shift``: evaluation on the checkpoint's own env only).
Other added keys count as null."""


def _has_field(config: dict[str, Any], dotted: str) -> bool:
    """Whether the nested ``config`` holds the dotted field (``decision.env_reward_norm``)."""
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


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
    """Estimated seconds of the unfinished ``keys``: serial, per kind, and wall with ``workers``."""
    todo = [k for k in keys if not cells[k].done]
    serial = sum(cells[k].estimate_s for k in todo)
    speedup = cfg["estimate"]["parallel_speedup"] if cfg["workers"] > 1 else 1.0
    by_kind = {kind: sum(cells[k].estimate_s for k in todo if cells[k].kind == kind)
               for kind in ("artifact", "train", "eval", "score")}
    return {"cells": len(keys), "to_run": len(todo), "serial_s": serial, "wall_s": serial / speedup,
            **{f"{k}_s": v for k, v in by_kind.items()}}


def estimate_on_cluster(cells: dict[str, Cell], keys: list[str], cfg: dict[str, Any]) -> dict[str, float]:
    """Estimated wall seconds of the unfinished ``keys`` on ``cluster.nodes`` machines of
    ``cluster.cpus_per_node`` cores (:func:`gapl.experiments.ray_cluster.cluster_estimate`: each cell
    its single-cell estimate, holding the CPUs its Ray task declares, after the cells it needs).
    Returns ``{"nodes", "cpus_per_node", "wall_s", "critical_path_s"}``."""
    from gapl.experiments.runner import cell_cpus, cell_threads

    cluster = ClusterConfig.from_dict(cfg.get("cluster"))
    todo = [k for k in keys if not cells[k].done]
    threads = cell_threads(cfg["workers"])
    out = cluster_estimate({k: cells[k].estimate_s for k in todo}, {k: cells[k].deps for k in todo},
                           {k: cell_cpus(cells[k], threads) for k in todo}, cluster.nodes,
                           cluster.estimate_cpus_per_node)
    return {"nodes": cluster.nodes, "cpus_per_node": cluster.estimate_cpus_per_node, **out}
