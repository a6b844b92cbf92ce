"""The plan of the paper's tables (``recipes/paper_tables.py``): the job's config, its cells and their order.

* The job's config: :class:`PaperTablesConfig`, one typed section per concern (``cluster``:
  :class:`gapl.experiments.ray_cluster.ClusterConfig`; ``llm``, ``case_study``, ``estimate``; ``budgets``: the
  three :class:`BudgetConfig`, each with its per-table sections and ``envsens``), every field with its default,
  doc and allowed values (:func:`gapl.config.option`); the budgets' values are :data:`BUDGET_DEFAULTS`. It is
  registered in Hydra as :data:`SCHEMA_NAME`, which ``recipes/config/paper_tables.yaml`` composes.
  :func:`validate` (:meth:`PaperTablesConfig.from_dict`) checks every field before any work;
  :func:`config_values` is the plain dict the plan, the runner and the report read; :func:`selected_tables`.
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
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from gapl.config import (
    ConfigError,
    check_choice,
    check_config,
    check_float,
    check_int,
    check_keys,
    from_mapping,
    interpolate,
    load_recipe_config,
    option,
    to_mapping,
)
from gapl.decision.pipeline import LEGACY_ADVICE_CREDIT, LEGACY_ENV_REWARD_NORM, PRESETS
from gapl.experiments.ray_cluster import ClusterConfig, cluster_estimate
from gapl.llm.evaluator import LLMConfig

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = ROOT / "recipes" / "config"
TABLES = ("table1", "table2", "table3", "fig3", "appf", "table4", "envsens")
"""The tables and figures ``tables=`` selects from (``all``: every one)."""
BUDGETS = ("tiny", "small", "paper")
"""The ``budget=`` values: the fields of :class:`BudgetsConfig` (their values: :data:`BUDGET_DEFAULTS`)."""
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


# ------------------------------------------------------------------------------------ config

SCHEMA_NAME = "paper_tables_schema"
"""Hydra ``ConfigStore`` name of :class:`PaperTablesConfig`'s defaults (``defaults: [paper_tables_schema, _self_]``
in ``recipes/config/paper_tables.yaml``)."""

METHOD_LABELS = {"gapl": "GAPL", "ppo": "PPO (plain, wo_distiller)", "idm_mobil": "IDM/MOBIL", "random": "Random",
                 "saycan": "SayCan-style", "reflexion": "Reflexion-style", "rollout": "Rollout (Plan-R1-like)",
                 "world_model": "World model (LLMCWM-like)"}
"""The default ``method_labels``: Table 1's columns, in order, trained methods first (planners:
:data:`gapl.evaluation.planners.PLANNERS`; ``docs/baselines.md``)."""

WEIGHT_CONFIGS = {"red": [0.3, 0.1, 0.6], "green": [0.5, 0.2, 0.3], "yellow": [0.2, 0.6, 0.2],
                  "blue": [0.3, 0.6, 0.1]}
"""The default ``weight_configs``: Appendix F's four (w_llm, w_gro, w_env) schemes; ``blue`` is the paper's best and
the weights of every table but Appendix F."""

BUDGET_DEFAULTS: dict[str, dict[str, Any]] = {
    # tests: 1 scenario (+2 highway envsens evaluations), 1 seed, 64 frames, 1 short episode per evaluation, 12 cells
    "tiny": {
        "seeds": [0],
        "sensitivity_seeds": [0],  # Table 3, Fig. 3, Appendix F
        "frames": 64,
        "frames_per_batch": 32,
        "num_envs": 1,  # 1: in-process, no env worker start-up
        "eval_episodes": 1,
        "eval_max_steps": 6,
        "warmup_samples": 60,  # Table 1's warm-up (paper: 24000)
        "vehicles_count": 5,  # N (paper and other budgets: 10)
        "grounder": {"max_epochs": 2, "patience": 10},
        "train_overrides": {"ppo.minibatch": 16, "ppo.epochs": 1, "ppo.d_model": 16},
        "table1": {"scenarios": ["merge"], "methods": ["gapl", "idm_mobil", "world_model"]},
        "table2": {"scenarios": ["merge"], "presets": ["wo_sim", "gapl"]},
        "table3": {"scenario": "merge", "sizes": [0, 60], "paper_sizes": [0, 24000]},
        "fig3": {"scenarios": ["merge"], "lengths": [10]},
        "appf": {"scenarios": ["merge"], "configs": ["blue"]},
        "table4": {"scenarios": ["merge"]},
        # 2 cells, no training: the table's code path
        "envsens": {"scenario": "highway", "seeds": [0], "eval_episodes": 1, "methods": ["idm_mobil"],
                    "grid_methods": [], "grid": {"lanes_count": [2, 4], "vehicles_density": [2]}},
    },
    # fits in 2 hours here (317 cells, 92 min measured: docs/paper_tables.md)
    "small": {
        "seeds": [0, 1, 2],  # Tables 1, 2 (and 4)
        "sensitivity_seeds": [0, 1],  # Table 3, Fig. 3, Appendix F
        # 16 PPO iterations of 256 frames: plain PPO's success curve is flat from 4,096 frames on highway, merge
        # and intersection (docs/learning_curves.md)
        "frames": 4096,
        "frames_per_batch": 256,
        "num_envs": 4,  # paper, Appendix A
        "eval_episodes": 8,
        "eval_max_steps": None,
        "warmup_samples": 2400,  # the paper's sizes / 10
        "vehicles_count": 10,
        # the paper's; 60 / 10 leaves the grounder near the mean (docs/grounder.md)
        "grounder": {"max_epochs": 300, "patience": 20},
        "train_overrides": {},
        "table1": {"scenarios": ["highway", "merge", "roundabout", "intersection"],
                   "methods": ["gapl", "ppo", "idm_mobil", "random", "saycan", "reflexion", "rollout", "world_model"]},
        "table2": {"scenarios": ["highway"], "presets": ["wo_llm", "wo_sim", "wo_distiller", "gapl"]},
        "table3": {"scenario": "intersection", "sizes": [0, 800, 1200, 1800, 2400],
                   "paper_sizes": [0, 8000, 12000, 18000, 24000]},
        "fig3": {"scenarios": ["highway"], "lengths": [8, 10, 12, 16]},  # Appendix A's L
        "appf": {"scenarios": ["highway"], "configs": ["red", "green", "yellow", "blue"]},
        "table4": {"scenarios": ["roundabout", "intersection"]},
        # 1 seed (no std), 2 episodes per cell; trained-at-one-configuration GAPL / PPO are Table 1's seed-0 runs,
        # the grid-trained ones 2 more runs and a warm-up + grounder over the grid
        "envsens": {"scenario": "highway", "seeds": [0], "eval_episodes": 2,
                    "methods": ["gapl", "ppo", "idm_mobil", "rollout"], "grid_methods": ["gapl", "ppo"],
                    "grid": {"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]}},
    },
    # Appendix A sizes; 920 cells, ~11 days wall here by the estimate
    "paper": {
        "seeds": [0, 1, 2, 3, 4],
        "sensitivity_seeds": [0, 1, 2, 3, 4],
        "frames": 200000,
        "frames_per_batch": 256,
        "num_envs": 4,
        "eval_episodes": 20,
        "eval_max_steps": None,
        "warmup_samples": 24000,
        "vehicles_count": 10,
        "grounder": {"max_epochs": 300, "patience": 20},
        "train_overrides": {},
        "table1": {"scenarios": ["highway", "merge", "roundabout", "intersection"],
                   "methods": ["gapl", "ppo", "idm_mobil", "random", "saycan", "reflexion", "rollout", "world_model"]},
        "table2": {"scenarios": ["highway", "merge", "roundabout", "intersection"],
                   "presets": ["wo_llm", "wo_sim", "wo_distiller", "gapl"]},
        "table3": {"scenario": "intersection", "sizes": [0, 8000, 12000, 18000, 24000],
                   "paper_sizes": [0, 8000, 12000, 18000, 24000]},
        "fig3": {"scenarios": ["highway", "merge", "roundabout", "intersection"], "lengths": [8, 10, 12, 16]},
        "appf": {"scenarios": ["highway", "merge", "roundabout", "intersection"],
                 "configs": ["red", "green", "yellow", "blue"]},
        "table4": {"scenarios": ["roundabout", "intersection"]},
        "envsens": {"scenario": "highway", "seeds": [0, 1, 2, 3, 4], "eval_episodes": 20,  # Appendix A grid
                    "methods": ["gapl", "ppo", "idm_mobil", "rollout"], "grid_methods": ["gapl", "ppo"],
                    "grid": {"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]}},
    },
}
"""The values of the three budgets (``budgets.tiny``, ``budgets.small``, ``budgets.paper``): the one place they are
written (what each shrinks: ``docs/paper_tables.md``). Each sets every field of :class:`BudgetConfig`; they are
the defaults of :class:`BudgetsConfig`'s fields, so ``budgets.small.frames=4096`` overrides one value."""


def _check_list(name: str, value: Any, allowed: Any = None, *, nonempty: bool = False) -> None:
    """``value`` must be a list (non-empty if ``nonempty``) of ``allowed`` values (``None``: any)."""
    hint = f"; allowed values: {list(allowed)}" if allowed is not None else ""
    if not isinstance(value, list):
        raise ConfigError(f"{name}={value!r} must be a list{hint}")
    if nonempty and not value:
        raise ConfigError(f"{name} is empty{hint}")
    if allowed is not None:
        for v in value:
            check_choice(f"{name}[]", v, allowed)


def _check_seeds(name: str, seeds: Any, example: str) -> None:
    """``seeds``: a non-empty list of distinct integers >= 0."""
    if not isinstance(seeds, list) or not seeds or len(set(map(repr, seeds))) != len(seeds):
        raise ConfigError(f"{name}={seeds!r} must be a non-empty list of distinct integers, e.g. {example}")
    for s in seeds:
        check_int(f"{name}[]", s, min_value=0)


@dataclass(frozen=True)
class GrounderBudget:
    """A budget's ``grounder:`` the grounder training of its artifact cells (``recipes/gapl_ppo.py grounder.*``)."""

    max_epochs: int = option(doc="grounder.max_epochs of every artifact cell (in the grounder's directory name)",
                             min=1)
    patience: int = option(doc="grounder.patience: epochs without a better validation loss before it stops", min=1)


@dataclass(frozen=True)
class Table1Budget:
    """A budget's ``table1:`` Table 1, every method on every scenario (Table 4 reads its cells)."""

    scenarios: list = option(doc="the rows: a non-empty list of gapl.envs.SCENARIOS")
    methods: list = option(doc="the columns: keys of method_labels (trained: gapl, ppo; the others are planners); "
                               "must include gapl")


@dataclass(frozen=True)
class Table2Budget:
    """A budget's ``table2:`` Table 2, the ablation presets."""

    scenarios: list = option(doc="a non-empty list of gapl.envs.SCENARIOS")
    presets: list = option(doc="recipes/gapl_ppo.py presets (gapl.decision.pipeline.PRESETS)")


@dataclass(frozen=True)
class Table3Budget:
    """A budget's ``table3:`` Table 3, the warm-up size (size 0: no grounder, preset wo_sim)."""

    scenario: str = option(doc="one of gapl.envs.SCENARIOS")
    sizes: list = option(doc="warm-up samples of this budget, integers >= 0 (0: no grounder)")
    paper_sizes: list = option(doc="the paper's size of each entry of sizes (the table's labels); same length")


@dataclass(frozen=True)
class Fig3Budget:
    """A budget's ``fig3:`` Fig. 3, the rollout length L."""

    scenarios: list = option(doc="a non-empty list of gapl.envs.SCENARIOS")
    lengths: list = option(doc="rollout lengths L, integers in [1, 100] (warm-up rollouts, LLM prompt)")


@dataclass(frozen=True)
class AppFBudget:
    """A budget's ``appf:`` Appendix F, the reward weight schemes."""

    scenarios: list = option(doc="a non-empty list of gapl.envs.SCENARIOS")
    configs: list = option(doc="keys of weight_configs")


@dataclass(frozen=True)
class Table4Budget:
    """A budget's ``table4:`` Table 4, decision time and LLM use, from Table 1's evaluation records."""

    scenarios: list = option(doc="a non-empty list of table1.scenarios")


@dataclass(frozen=True)
class EnvsensBudget:
    """A budget's ``envsens:`` the environment-sensitivity table (:meth:`PlanBuilder.env_sensitivity`)."""

    scenario: str = option(doc="highway: the grid's knobs exist there only", choices=("highway",))
    seeds: list = option(doc="training and evaluation seeds: a non-empty list of distinct integers >= 0")
    eval_episodes: int = option(doc="evaluation episodes per seed and grid cell", min=1)
    methods: list = option(doc="trained at the tables' configuration (gapl, ppo: Table 1's runs) or planners "
                               "(gapl.experiments.env_sensitivity.METHODS)")
    grid_methods: list = option(doc="trained over grid, with a warm-up and grounder drawn over it: keys of "
                                    "gapl.experiments.plan.TRAINED")
    grid: dict = option(doc="the cells, {knob: [values]} (gapl.envs.grid.EnvGrid), e.g. "
                            "{lanes_count: [2, 3, 4], vehicles_density: [2, 3]}")

    def check_in(self, q: str, vehicles_count: int) -> None:
        """The lists and the grid, with field names under ``q`` (``budgets.<budget>.envsens``)."""
        from gapl.envs.grid import EnvGrid
        from gapl.experiments.env_sensitivity import METHODS

        _check_seeds(f"{q}.seeds", self.seeds, "[0]")
        for key, allowed in (("methods", METHODS), ("grid_methods", TRAINED)):
            _check_list(f"{q}.{key}", getattr(self, key), allowed)
        if not self.methods and not self.grid_methods:
            raise ConfigError(f"{q}.methods and {q}.grid_methods are both empty; allowed values: {list(METHODS)} "
                              f"and {list(TRAINED)}")
        EnvGrid.from_mapping(self.grid, self.scenario, vehicles_count=vehicles_count, field=f"{q}.grid")


@dataclass(frozen=True)
class BudgetConfig:
    """One budget (``budgets.<name>``): the sizes every table is run at. No field has a default here: each budget
    sets all of them (their values: :data:`BUDGET_DEFAULTS`). Scalar fields are checked by their metadata in every
    budget; the lists and the rules about several fields in the selected budget (:meth:`check_in`)."""

    seeds: list = option(doc="training and evaluation seeds of Tables 1, 2 and 4: distinct integers >= 0")
    sensitivity_seeds: list = option(doc="seeds of Table 3, Fig. 3 and Appendix F: distinct integers >= 0")
    frames: int = option(doc="ppo.total_frames of every training run, >= frames_per_batch", min=1)
    frames_per_batch: int = option(doc="ppo.frames_per_batch, a multiple of num_envs", min=1)
    num_envs: int = option(doc="ppo.num_envs, parallel envs per training run (1: in-process)", min=1, max=64)
    eval_episodes: int = option(doc="evaluation episodes per seed of every evaluation cell", min=1)
    eval_max_steps: int | None = option(doc="cap on decision steps per evaluation episode (null: the env's own end)",
                                        min=1)
    warmup_samples: int = option(doc="warm-up (state, action) samples of every table but Table 3 (paper: 24000)",
                                 min=1)
    vehicles_count: int = option(doc="N, observed vehicles (ego included) of every cell", min=2, max=50)
    grounder: GrounderBudget = field()
    train_overrides: dict = option(doc="further recipes/gapl_ppo.py overrides of every training and artifact cell "
                                       "(dotted keys or nested), e.g. {ppo.epochs: 1}")
    table1: Table1Budget = field()
    table2: Table2Budget = field()
    table3: Table3Budget = field()
    fig3: Fig3Budget = field()
    appf: AppFBudget = field()
    table4: Table4Budget = field()
    envsens: EnvsensBudget = field()

    def check_in(self, p: str, cfg: PaperTablesConfig) -> None:
        """The lists and the rules about several fields, with field names under ``p`` (``budgets.<budget>``);
        ``cfg``: the whole config (``method_labels``, ``weight_configs``)."""
        from gapl.envs import SCENARIOS

        for key in ("seeds", "sensitivity_seeds"):
            _check_seeds(f"{p}.{key}", getattr(self, key), "[0,1]")
        check_int(f"{p}.frames", self.frames, min_value=self.frames_per_batch)
        if self.frames_per_batch % self.num_envs:
            raise ConfigError(f"{p}.frames_per_batch={self.frames_per_batch} must be a multiple of "
                              f"{p}.num_envs={self.num_envs}")
        for table in ("table1", "table2", "fig3", "appf", "table4"):
            _check_list(f"{p}.{table}.scenarios", getattr(self, table).scenarios, SCENARIOS, nonempty=True)
        _check_list(f"{p}.table1.methods", self.table1.methods, cfg.method_labels)
        if "gapl" not in self.table1.methods:
            raise ConfigError(f"{p}.table1.methods must include 'gapl' (the tested method)")
        _check_list(f"{p}.table2.presets", self.table2.presets, PRESETS)
        t3 = self.table3
        check_choice(f"{p}.table3.scenario", t3.scenario, SCENARIOS)
        if not (isinstance(t3.sizes, list) and isinstance(t3.paper_sizes, list)) or not t3.sizes \
                or len(t3.sizes) != len(t3.paper_sizes):
            raise ConfigError(f"{p}.table3.sizes and paper_sizes must be non-empty lists of the same length")
        for key in ("sizes", "paper_sizes"):
            for x in getattr(t3, key):
                check_int(f"{p}.table3.{key}[]", x, min_value=0)
        _check_list(f"{p}.fig3.lengths", self.fig3.lengths)
        for x in self.fig3.lengths:
            check_int(f"{p}.fig3.lengths[]", x, min_value=1, max_value=100)
        _check_list(f"{p}.appf.configs", self.appf.configs, cfg.weight_configs)
        for s in self.table4.scenarios:
            if s not in self.table1.scenarios:
                raise ConfigError(f"{p}.table4.scenarios[]={s!r} must be one of Table 1's scenarios "
                                  f"{self.table1.scenarios} (Table 4 reads Table 1's evaluation records)")
        self.envsens.check_in(f"{p}.envsens", self.vehicles_count)


def _default_budget(name: str) -> BudgetConfig:
    return from_mapping(BudgetConfig, copy.deepcopy(BUDGET_DEFAULTS[name]), f"budgets.{name}", strict=False)


@dataclass(frozen=True)
class BudgetsConfig:
    """``budgets:`` the three sizes ``budget=`` selects from; each field's default is its entry of
    :data:`BUDGET_DEFAULTS`. The report puts the selected budget beside ``paper``."""

    tiny: BudgetConfig = field(default_factory=lambda: _default_budget("tiny"))
    small: BudgetConfig = field(default_factory=lambda: _default_budget("small"))
    paper: BudgetConfig = field(default_factory=lambda: _default_budget("paper"))


@dataclass(frozen=True)
class TablesLLMConfig:
    """``llm:`` the LLM settings every cell gets (``llm.model``, ``llm.cache_path`` of its recipe); the other
    :class:`gapl.llm.evaluator.LLMConfig` fields keep the recipes' defaults."""

    model: str = option(LLMConfig.model, "any litellm model string; gapl-rules/v1 is rule-based, not a language "
                                         "model")
    cache_path: str | None = option(LLMConfig.cache_path, "the sqlite response cache all cells share (null: none)")


@dataclass(frozen=True)
class CaseStudyConfig:
    """``case_study:`` the Fig. 4-like figure: seed 0, episode 0 of each method."""

    scenarios: list = option(default_factory=lambda: ["intersection", "roundabout"],
                             doc="those in Table 1 are drawn; none of them: Table 1's first scenario")
    methods: list = option(default_factory=lambda: ["gapl", "ppo", "rollout", "world_model"],
                           doc="planners (gapl.evaluation.planners.PLANNERS); those in Table 1 are drawn")

    def check(self) -> None:
        from gapl.envs import SCENARIOS
        from gapl.evaluation.planners import PLANNERS

        _check_list("case_study.scenarios", self.scenarios, SCENARIOS)
        _check_list("case_study.methods", self.methods, PLANNERS)


ESTIMATE_SCENARIO_FIELDS = ("train_frames_per_s", "warmup_samples_per_s", "env_steps_per_s", "episode_steps")
"""The fields of :class:`EstimateConfig` that hold one positive number per scenario."""


@dataclass(frozen=True)
class EstimateConfig:
    """``estimate:`` cell speeds on this machine (2 cores), measured on the small budget's cells running two at a
    time (``workers=2``), used only for the time estimate printed before work (``docs/paper_tables.md`` says where
    each number comes from)."""

    train_frames_per_s: dict = option(default_factory=lambda: {"highway": 38, "merge": 38, "roundabout": 32,
                                                               "intersection": 20},
                                      doc="PPO frames per second of a training cell per scenario (4 envs, GAPL "
                                          "stack; plain PPO: x1.2)")
    warmup_samples_per_s: dict = option(default_factory=lambda: {"highway": 24, "merge": 27, "roundabout": 17,
                                                                 "intersection": 8.6},
                                        doc="warm-up samples per second per scenario (L = 10, 2 workers; x 10 / L)")
    env_steps_per_s: dict = option(default_factory=lambda: {"highway": 90, "merge": 140, "roundabout": 80,
                                                            "intersection": 50},
                                   doc="evaluation decision steps per second per scenario, one core (rollout: "
                                       "/ (1 + 3 L))")
    episode_steps: dict = option(default_factory=lambda: {"highway": 30, "merge": 20, "roundabout": 11,
                                                          "intersection": 13},
                                 doc="decision steps of a full episode per scenario (capped by eval_max_steps)")
    score_steps_per_s: float = option(100.0, "shaped-return replay steps per second (recipes/shaped_return.py): "
                                             "measured 2.9 s per small-budget cell", min=0.0, min_inclusive=False)
    cell_start_s: float = option(1.0, "seconds per cell for its config, env construction and result (a Ray worker "
                                      "runs up to 16 cells, so imports are paid once per worker)", min=0.0)
    grounder_s: float = option(15.0, "seconds of grounder training per artifact cell", min=0.0)
    parallel_speedup: float = option(1.56, "the estimated single-cell time (these speeds) over the plan's wall "
                                           "time with workers=2 (measured 158 / 101 min = 1.56 on the small budget, "
                                           "docs/paper_tables.md)", min=0.0, min_inclusive=False)

    def check(self) -> None:
        from gapl.envs import SCENARIOS

        for key in ESTIMATE_SCENARIO_FIELDS:
            values = getattr(self, key)
            for s in SCENARIOS:
                if s not in values:
                    raise ConfigError(f"estimate.{key} lacks scenario {s!r}; allowed keys: {list(SCENARIOS)}")
                check_float(f"estimate.{key}.{s}", values[s], min_value=0.0, min_inclusive=False)


@dataclass(frozen=True)
class PaperTablesConfig:
    """``recipes/paper_tables.py``'s config: which budget and tables, where, how many cells at a time, and the
    sizes of each budget. Every default is written here (the budgets' values: :data:`BUDGET_DEFAULTS`);
    ``recipes/config/paper_tables.yaml`` composes the Hydra schema :data:`SCHEMA_NAME`. Built and checked by
    :meth:`from_dict` (:func:`validate`); the plan, the runner and the report read its plain dict
    (:meth:`to_dict`). ``${...}`` in ``out``, ``runs`` and ``artifacts`` are replaced by the config's values."""

    budget: str = option("small", "the budget: tiny (tests), small (2 hours here), paper (Appendix A)",
                         choices=BUDGETS)
    tables: str | list = option("all", f"all, or a list of: {' '.join(TABLES)}")
    out: str = option("docs/results/${budget}", "the report's directory: tables.md, results.json, PNGs")
    runs: str = option("runs/paper/${budget}", "one directory per cell (training run / evaluation)")
    artifacts: str = option("artifacts/paper", "warm-up data and grounders, one per (scenario, N, L, samples); "
                                               "shared by budgets")
    workers: int = option(2, "CPUs of the embedded Ray: cells at the same time (each in its own Ray worker process)", min=1,
                          max=16)
    retries: int = option(2, "times a cell whose worker process died is run again (it resumes)", min=0, max=10)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    horizon: int = option(10, "L of every table but Fig. 3 (warm-up rollouts, LLM prompt)", min=1, max=100)
    dry_run: bool = option(False, "print the plan and the time estimate, run nothing")
    report_only: bool = option(False, "write the tables from the cells finished so far, run nothing")
    progress: bool = option(True, "one line per finished cell")
    llm: TablesLLMConfig = field(default_factory=TablesLLMConfig)
    method_labels: dict = option(default_factory=lambda: dict(METHOD_LABELS),
                                 doc="Table 1's columns, in order: planner -> label (gapl.evaluation.planners; "
                                     "docs/baselines.md); trained methods first")
    weight_configs: dict = option(default_factory=lambda: copy.deepcopy(WEIGHT_CONFIGS),
                                  doc="Appendix F: name -> [w_llm, w_gro, w_env], each in [0, 1], summing to 1; "
                                      "blue: the weights of every other table")
    case_study: CaseStudyConfig = field(default_factory=CaseStudyConfig)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    budgets: BudgetsConfig = field(default_factory=BudgetsConfig)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any] | PaperTablesConfig) -> PaperTablesConfig:
        """The checked config of a plain nested dict (Hydra's; missing keys: the defaults) or of a
        ``PaperTablesConfig``; ``${...}`` in ``out``, ``runs`` and ``artifacts`` resolved. A budget given as a
        mapping sets every field (a budget has no defaults of its own). A ``defaults`` entry (the Hydra defaults
        list, as ``OmegaConf.load`` of the recipe's YAML returns it) is not a field and is left out.
        :class:`ConfigError` names the dotted field and the allowed values."""
        if isinstance(raw, cls):
            return check_config(raw).resolved()
        if not isinstance(raw, Mapping):
            raise ConfigError(f"config={raw!r} must be a mapping")
        raw = {k: v for k, v in raw.items() if k != "defaults"}
        budgets = raw.get("budgets")
        if isinstance(budgets, Mapping):
            for name, b in budgets.items():
                if name in BUDGETS:
                    _check_complete(BudgetConfig, b, f"budgets.{name}", "every budget sets")
        return from_mapping(cls, raw).resolved()

    def to_dict(self) -> dict[str, Any]:
        """The plain nested dict (what the plan, the runner and the report read)."""
        return to_mapping(self)

    def resolved(self) -> PaperTablesConfig:
        """The config with ``${key}`` / ``${section.key}`` in ``out``, ``runs`` and ``artifacts`` replaced."""
        return dataclasses.replace(self, **{k: interpolate(self, getattr(self, k)) for k in ("out", "runs",
                                                                                            "artifacts")})

    @property
    def selected(self) -> BudgetConfig:
        """The budget ``budget`` names."""
        return getattr(self.budgets, self.budget)

    def check(self) -> None:
        """``tables``, ``method_labels``, ``weight_configs`` and the selected budget (:meth:`BudgetConfig.check_in`);
        each value alone is checked by its field's metadata."""
        from gapl.evaluation.planners import PLANNERS

        for t in selected_tables(self):
            check_choice("tables[]", t, TABLES)
        check_keys("method_labels", self.method_labels, PLANNERS)
        for name, w in self.weight_configs.items():
            if not (isinstance(w, list) and len(w) == 3):
                raise ConfigError(f"weight_configs.{name}={w!r} must be [w_llm, w_gro, w_env]")
            for i, x in enumerate(w):
                check_float(f"weight_configs.{name}[{i}]", x, min_value=0.0, max_value=1.0)
            if not math.isclose(sum(w), 1.0, abs_tol=1e-6):
                raise ConfigError(f"weight_configs.{name}={w!r} must sum to 1 (the paper's constraint)")
        if "blue" not in self.weight_configs:
            raise ConfigError(f"weight_configs lacks 'blue' (the weights of every table but Appendix F); "
                              f"given keys: {sorted(self.weight_configs)}")
        self.selected.check_in(f"budgets.{self.budget}", self)


def _check_complete(cls: type, raw: Any, prefix: str, sets: str = "it sets") -> None:
    """A budget section given as a mapping has no unknown key and sets every field of ``cls`` (nested sections
    too); anything but a mapping is left to :func:`gapl.config.from_mapping`'s error."""
    if not isinstance(raw, Mapping):
        return
    names = [f.name for f in dataclasses.fields(cls)]
    check_keys(prefix, raw, names)
    missing = sorted(set(names) - set(raw))
    if missing:
        raise ConfigError(f"{prefix} lacks {missing}; {sets} {names}")
    hints = typing.get_type_hints(cls)
    for name in names:
        if dataclasses.is_dataclass(hints[name]):
            if raw[name] is None:
                raise ConfigError(f"{prefix}.{name}=None must be a mapping; allowed keys: "
                                  f"{[f.name for f in dataclasses.fields(hints[name])]}")
            _check_complete(hints[name], raw[name], f"{prefix}.{name}")


def register_schema() -> None:
    """Register :data:`SCHEMA_NAME` (the defaults of :class:`PaperTablesConfig`) in Hydra's ``ConfigStore``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=PaperTablesConfig().to_dict())


register_schema()


def validate(cfg: Mapping[str, Any] | PaperTablesConfig) -> PaperTablesConfig:
    """Check every field of this recipe's config before any work (:meth:`PaperTablesConfig.from_dict`); returns
    the checked typed config."""
    return PaperTablesConfig.from_dict(cfg)


def config_values(cfg: Mapping[str, Any] | PaperTablesConfig) -> dict[str, Any]:
    """The plain nested dict the plan, the runner and the report read, of a checked config or of a mapping
    checked by :func:`validate` (missing keys: the defaults)."""
    return (cfg if isinstance(cfg, PaperTablesConfig) else validate(cfg)).to_dict()


def selected_tables(cfg: Mapping[str, Any] | PaperTablesConfig) -> list[str]:
    """The tables ``tables=`` selects (``all``, one name or a list)."""
    t = cfg.tables if isinstance(cfg, PaperTablesConfig) else cfg["tables"]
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
    """Builds the cells of every table, one cell per distinct job (cells are shared across tables). ``cfg``: the
    plain dict of a checked :class:`PaperTablesConfig` (:func:`config_values`)."""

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


def make_plan(cfg: Mapping[str, Any] | PaperTablesConfig) -> tuple[dict[str, Cell], dict[str, list[dict[str, Any]]]]:
    """All cells, and per table its entries (each: labels + the eval/train cells it reads). ``cfg``: a checked
    :class:`PaperTablesConfig` or a mapping, checked first (:func:`config_values`; missing keys: the defaults)."""
    cfg = config_values(cfg)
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
LEGACY_VALUES = {"decision.env_reward_norm": LEGACY_ENV_REWARD_NORM, "decision.advice_credit": LEGACY_ADVICE_CREDIT,
                 "env_shift": False,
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
