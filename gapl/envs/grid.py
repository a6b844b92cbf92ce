"""Env configurations beyond one fixed set of knobs: shifts between them and the paper's grid.

Paper, Appendix A ("Environment Configuration"): lanes count {2, 3, 4} x vehicles density {2, 3}
(:data:`PAPER_GRID`). Two uses:

* **Evaluation under a configuration shift.** A policy trained with one ``env`` section
  (``{"vehicles_count": N, "knobs": {...}}``) can be evaluated with another when both give the same
  observation and action spaces: :func:`env_spaces` describes them (observation type, features,
  ``N``, shape; action type and number of actions) and :func:`check_env_match` compares two env
  sections, strictly (the knobs must match, ``fast_sim`` aside) or, with ``env_shift=True``, by
  their spaces only. ``recipes/evaluate.py env_shift=true`` uses it.
* **Training over a grid.** :class:`EnvGrid` is a validated grid of knob values (e.g.
  ``{"lanes_count": [2, 3, 4], "vehicles_density": [2, 3]}``) and :class:`GridEnvWrapper` (what
  :func:`gapl.envs.make_gym_env` returns for ``grid=...``) draws one cell per reset from a generator
  seeded by the reset's seed, applies it through highway-env's ``configure`` before the reset and
  reports it in the info (:data:`GRID_INFO_KEYS`; in the TorchRL td through
  :func:`gapl.envs.make_env`). :func:`finished_episode_cells` reads the cells of the episodes that
  ended in a collected batch. The main job trains over a grid with
  ``python recipes/gapl_ppo.py env.grid='{lanes_count: [2, 3, 4], vehicles_density: [2, 3]}'``
  (:class:`gapl.decision.config.EnvConfig`): its training envs, warm-up episodes (each episode's cell
  from its reset seed, :func:`seeded_cell_index`) and final evaluation draw their cells from the grid,
  and its history logs the cell of every finished episode.

Example:
    >>> from gapl.envs import make_gym_env
    >>> env = make_gym_env("highway", vehicles_count=5, grid={"lanes_count": [2, 4], "vehicles_density": [2, 3]})
    >>> obs, info = env.reset(seed=0)
    >>> int(info["grid_lanes_count"]) == env.unwrapped.config["lanes_count"]
    True
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gapl.config import ConfigError
from gapl.envs.scenarios import GAPLInfoWrapper, scenario_config

PAPER_GRID: dict[str, tuple] = {"lanes_count": (2, 3, 4), "vehicles_density": (2, 3)}
"""The paper's environment grid (Appendix A): 3 x 2 = 6 cells."""

GRID_KNOBS: tuple[str, ...] = ("lanes_count", "vehicles_density")
"""Knobs a grid may vary (highway only: :func:`gapl.envs.scenario_config`)."""

GRID_INFO_KEYS: tuple[str, ...] = ("grid_cell", "grid_lanes_count", "grid_vehicles_density")
"""Info keys of a :class:`GridEnvWrapper`: the drawn cell's index in :meth:`EnvGrid.cells` and its
lanes count and vehicles density (highway-env's configured values, for a knob the grid does not vary too)."""

_GRID_SEED_TAG = 0x67726964  # "grid": the cell draws get a stream of their own, apart from highway-env's


# ------------------------------------------------------------------------------------ spaces and shifts


def env_spaces(scenario: str, vehicles_count: int = 10, knobs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What a policy's input and output depend on, for one env configuration.

    Keys: ``observation.type``, ``observation.features``, ``observation.vehicles_count`` (``N``),
    ``observation.shape`` and ``observation.dtype`` (of the built env's observation space),
    ``action.type`` and ``action.n`` (number of discrete actions). The env is built with stock
    highway-env (``fast_sim`` gives the same spaces) and closed; no reset.
    """
    import gymnasium as gym

    knobs = {k: v for k, v in dict(knobs or {}).items() if k != "fast_sim"}
    env_id, config = scenario_config(scenario, vehicles_count=vehicles_count, **knobs)
    env = gym.make(env_id, config=config)
    try:
        core = env.unwrapped
        obs_space, act_space = core.observation_space, core.action_space
        return {
            "observation.type": config["observation"].get("type"),
            "observation.features": list(config["observation"].get("features", [])),
            "observation.vehicles_count": int(config["observation"].get("vehicles_count", 0)),
            "observation.shape": tuple(int(s) for s in obs_space.shape),
            "observation.dtype": str(obs_space.dtype),
            "action.type": config["action"].get("type"),
            "action.n": int(getattr(act_space, "n", -1)),
        }
    finally:
        env.close()


def env_section(env: Mapping[str, Any]) -> dict[str, Any]:
    """An ``env`` section as ``{"vehicles_count": int, "knobs": dict}`` (plus ``grid`` when it has one)."""
    out = {"vehicles_count": int(env.get("vehicles_count", 10)), "knobs": dict(env.get("knobs") or {})}
    if env.get("grid") is not None:
        out["grid"] = {k: list(v) for k, v in dict(env["grid"]).items()}
    return out


def _label(env: Mapping[str, Any]) -> str:
    text = f"env.vehicles_count={env['vehicles_count']} and env.knobs={dict(env['knobs'])}"
    return text + (f" and env.grid={env['grid']}" if env.get("grid") else "")


def space_mismatches(scenario: str, train: Mapping[str, Any], evaluation: Mapping[str, Any]) -> list[str]:
    """``["<field>: <train value> (training) vs <eval value> (evaluation)", ...]`` for each field of
    :func:`env_spaces` that differs between two env sections (empty: the same spaces). A training
    section's ``grid`` does not enter: every cell of a valid :class:`EnvGrid` has its base's spaces."""
    a, b = env_section(train), env_section(evaluation)
    sa = env_spaces(scenario, a["vehicles_count"], a["knobs"])
    sb = env_spaces(scenario, b["vehicles_count"], b["knobs"])
    return [f"{k}: {sa[k]!r} (training) vs {sb[k]!r} (evaluation)" for k in sa if sa[k] != sb[k]]


def same_knobs(train: Mapping[str, Any], evaluation: Mapping[str, Any]) -> bool:
    """Whether two env sections have the same ``vehicles_count`` and knobs (``fast_sim`` aside: it
    gives bit-identical dynamics) and no training grid."""
    a, b = env_section(train), env_section(evaluation)

    def dynamics(knobs):
        return {k: v for k, v in knobs.items() if k != "fast_sim"}

    return (a["vehicles_count"] == b["vehicles_count"] and dynamics(a["knobs"]) == dynamics(b["knobs"])
            and not a.get("grid"))


def check_env_match(scenario: str, train: Mapping[str, Any], evaluation: Mapping[str, Any], *, what: str,
                    env_shift: bool = False) -> None:
    """Checks that ``what`` (e.g. ``"checkpoint 'run/checkpoint.pt'"``), trained with the env section
    ``train``, may be evaluated with the env section ``evaluation``.

    ``env_shift=False``: the same ``vehicles_count`` and knobs (:func:`same_knobs`); otherwise a
    :class:`~gapl.config.ConfigError` naming both and the ``env_shift=true`` alternative.
    ``env_shift=True``: the same observation and action spaces (:func:`space_mismatches`); otherwise a
    ``ConfigError`` naming each differing field with both values."""
    a, b = env_section(train), env_section(evaluation)
    if not env_shift:
        if not same_knobs(a, b):
            raise ConfigError(
                f"{what} was trained with {_label(a)}; the evaluation uses {_label(b)}: set them to match, or pass "
                "env_shift=true to evaluate under a configuration shift (allowed when the observation and action "
                "spaces are the same)")
        return
    diffs = space_mismatches(scenario, a, b)
    if diffs:
        raise ConfigError(
            f"env_shift=true: {what} was trained with {_label(a)}, the evaluation uses {_label(b)}, and their "
            f"observation/action spaces differ: {'; '.join(diffs)}. A shift may change knobs such as lanes_count, "
            "vehicles_density or duration, not what the policy sees or does (env.vehicles_count N, observation "
            "features, action type)")


# ------------------------------------------------------------------------------------------ the grid


@dataclass(frozen=True)
class EnvGrid:
    """A grid of env knob values; a :class:`GridEnvWrapper` draws one cell per episode.

    Attributes:
        axes: ``((knob, (value, ...)), ...)`` with knobs from :data:`GRID_KNOBS`, in the order given;
            :meth:`cells` is their product (the first knob varies slowest).
    """

    axes: tuple[tuple[str, tuple], ...]

    @classmethod
    def from_mapping(cls, grid: Mapping[str, Sequence] | EnvGrid, scenario: str, *, vehicles_count: int = 10,
                     knobs: Mapping[str, Any] | None = None, field: str = "env.grid") -> EnvGrid:
        """A validated grid from ``{knob: [values]}`` (an :class:`EnvGrid` is checked again).

        Each knob must be one of :data:`GRID_KNOBS` and not also set in ``knobs``; each value list
        non-empty without duplicates; every cell a valid :func:`gapl.envs.scenario_config` (the
        lanes count one of {2, 3, 4}, a density in (0, 5], scenario ``highway``) with the base
        config's observation and action sections. Errors are :class:`~gapl.config.ConfigError`
        naming ``field`` and the allowed values."""
        items = grid.axes if isinstance(grid, EnvGrid) else None
        if items is None:
            if not isinstance(grid, Mapping) or not grid:
                raise ConfigError(f"{field}={grid!r} must be a non-empty mapping of knob -> list of values, e.g. "
                                  f"{field}={{lanes_count: [2,3,4], vehicles_density: [2,3]}}; knobs: {list(GRID_KNOBS)}")
            items = tuple(grid.items())
        base = dict(knobs or {})
        axes = []
        for knob, values in items:
            if knob not in GRID_KNOBS:
                raise ConfigError(f"{field}.{knob}: unknown grid knob; allowed knobs: {list(GRID_KNOBS)}")
            if knob in base:
                raise ConfigError(f"{field}.{knob} and env.knobs.{knob}={base[knob]!r} are both set: a grid knob "
                                  "is drawn per episode, so leave it out of env.knobs")
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
                raise ConfigError(f"{field}.{knob}={values!r} must be a non-empty list of values, e.g. "
                                  f"{list(PAPER_GRID[knob])}")
            if len(set(values)) != len(values):
                raise ConfigError(f"{field}.{knob}={list(values)!r} has duplicates")
            axes.append((str(knob), tuple(values)))
        out = cls(tuple(axes))
        try:
            _, ref = scenario_config(scenario, vehicles_count=vehicles_count, **base)
        except ValueError as err:
            raise ConfigError(f"{field}: the base env config is invalid: {err}") from None
        for cell in out.cells():
            try:
                _, config = scenario_config(scenario, vehicles_count=vehicles_count, **base, **cell)
            except ConfigError as err:
                raise ConfigError(f"{field}: cell {cell}: {err}") from None
            except ValueError as err:  # a knob that does not apply to the scenario
                raise ConfigError(f"{field}: cell {cell}: {err}; grids apply to scenario 'highway'") from None
            for section in ("observation", "action"):
                if config[section] != ref[section]:
                    raise ConfigError(f"{field}: cell {cell} changes the {section} config ({config[section]} vs "
                                      f"{ref[section]}); every cell must give the same spaces")
        return out

    @property
    def knobs(self) -> tuple[str, ...]:
        """The knobs the grid varies."""
        return tuple(k for k, _ in self.axes)

    def cells(self) -> list[dict[str, Any]]:
        """Every cell as ``{knob: value}``, in product order (the index is the ``grid_cell`` info key)."""
        return [dict(zip(self.knobs, combo)) for combo in itertools.product(*(v for _, v in self.axes))]

    def to_mapping(self) -> dict[str, list]:
        """``{knob: [values]}`` (JSON-serialisable; :meth:`from_mapping` reads it back)."""
        return {k: list(v) for k, v in self.axes}


def cell_generator(seed: int) -> np.random.Generator:
    """The generator of a :class:`GridEnvWrapper`'s cell draws after ``reset(seed=seed)`` (a stream apart
    from highway-env's own RNG)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _GRID_SEED_TAG]))


def seeded_cell_index(grid: EnvGrid, seed: int) -> int:
    """The index in ``grid.cells()`` of the cell a :class:`GridEnvWrapper` draws at ``reset(seed=seed)``."""
    return int(cell_generator(seed).integers(len(grid.cells())))


class GridEnvWrapper(GAPLInfoWrapper):
    """:class:`~gapl.envs.GAPLInfoWrapper` that draws an :class:`EnvGrid` cell at every reset.

    ``reset(seed=s)`` reseeds the cell generator from ``s`` (a stream apart from highway-env's own
    RNG), a reset without a seed draws the next cell from it, so the sequence of cells is a function
    of the env's seed (TorchRL's ``set_seed`` resets with the seed once, later resets pass none). Before
    highway-env's reset the drawn cell is applied with ``configure`` (the road and the traffic of
    that episode are built from it). The info of every reset and step carries :data:`GRID_INFO_KEYS`.
    Before the first seeded reset, draws come from fresh OS entropy (like an unseeded highway-env).
    """

    def __init__(self, env, scenario: str, grid: EnvGrid):
        super().__init__(env, scenario)
        self.grid = grid
        self._cells = grid.cells()
        self.rng = np.random.default_rng()
        self.cell_index = -1

    @property
    def cell(self) -> dict[str, Any] | None:
        """The current episode's cell (None before the first reset)."""
        return self._cells[self.cell_index] if self.cell_index >= 0 else None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = cell_generator(seed)
        self.cell_index = int(self.rng.integers(len(self._cells)))
        self.env.unwrapped.configure(dict(self._cells[self.cell_index]))
        return super().reset(seed=seed, options=options)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        out = super()._info(info)
        config = self.env.unwrapped.config
        out["grid_cell"] = np.asarray(self.cell_index, dtype=np.int64)
        out["grid_lanes_count"] = np.asarray(int(config["lanes_count"]), dtype=np.int64)
        out["grid_vehicles_density"] = np.asarray(float(config["vehicles_density"]), dtype=np.float32)
        return out


def grid_info_spec(spec):
    """``spec`` (:func:`gapl.envs.scenarios.info_spec`) with the specs of :data:`GRID_INFO_KEYS` added."""
    import torch
    from torchrl.data import Composite, Unbounded

    extra = {"grid_cell": Unbounded((), dtype=torch.int64), "grid_lanes_count": Unbounded((), dtype=torch.int64),
             "grid_vehicles_density": Unbounded((), dtype=torch.float32)}
    return Composite({**{k: spec[k] for k in spec.keys()}, **extra}, shape=spec.shape)


def finished_episode_cells(td) -> list[dict[str, Any]]:
    """The cell of each episode that ended in a collected TorchRL batch ``td`` (a grid env's rollout or a
    collector's batch, any batch shape): ``[{"grid_cell": i, "lanes_count": l, "vehicles_density": d}, ...]``
    in the batch's flattened order, for a per-episode log."""
    done = td["next", "done"].reshape(-1)
    cells = td["next", "grid_cell"].reshape(-1)[done]
    lanes = td["next", "grid_lanes_count"].reshape(-1)[done]
    density = td["next", "grid_vehicles_density"].reshape(-1)[done]
    return [{"grid_cell": int(c), "lanes_count": int(l), "vehicles_density": float(d)}
            for c, l, d in zip(cells.tolist(), lanes.tolist(), density.tolist())]
