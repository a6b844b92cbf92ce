"""Exact fast paths for highway-env's hot code (installed as ``gapl.envs.fast_sim``).

``make_gym_env(scenario, fast_sim=True)`` (the default) builds the scenario from the env classes
here instead of highway-env's own. They run the same simulation, bit for bit: every float
operation that reaches a vehicle state, an observation, a reward or a termination is the one
highway-env performs, on the same inputs, in the same order. What changes is how often work is
done and how the candidates are found:

* **Observation** (:class:`FastKinematicObservation`): ``KinematicObservation.observe`` without
  pandas. The rows hold the same values ``Vehicle.to_dict`` computes (same properties, same
  subtraction of the observer's values), the normalisation calls ``utils.lmap`` and ``np.clip`` on
  the float64 columns as the DataFrame path does, then casts to float32. Only the features
  ``presence, x, y, vx, vy, heading, cos_h, sin_h`` and objects whose ``to_dict`` is
  ``Vehicle.to_dict`` or ``RoadObject.to_dict`` take this path; anything else falls back to the
  stock method.
* **Neighbour search** (:class:`FastRoad`, :class:`FastRegulatedRoad`): during ``Road.act()``
  no vehicle moves, so the lane occupancy (each object's ``local_coordinates`` and ``on_lane``
  on a lane, computed by highway-env's own methods) is computed once per lane per ``act()`` and
  reused by every ``neighbour_vehicles`` call of that ``act()``; the front/rear selection repeats
  highway-env's comparisons in highway-env's order. The cache exists only inside ``act()`` (it
  is ``None`` otherwise, so it never crosses a step or a ``copy.deepcopy``). Roads with
  ``neighbour_vehicles_connected_lanes`` use the stock search.
* **Collision pre-check** (``Road.step``): pairs whose centre distance, computed vectorised,
  exceeds highway-env's own spherical pre-check bound by a margin are skipped (stock would
  return at that check); every other pair runs the stock ``handle_collisions``, in stock order.
* **Closest lane** (:class:`FastRoadNetwork`): ``get_closest_lane_index`` computes an
  approximate ``distance_with_heading`` for all straight, sine and circular lanes at once with
  numpy, keeps the lanes within ``_PRESELECT_TOL`` of the approximate minimum (plus every lane
  whose approximation is not trustworthy: other lane types, circular lanes near their
  ``wrap_to_pi`` cut), and recomputes those with the stock scalar method; the first minimum
  wins, as ``np.argmin`` does. A vectorised formula alone is not exact (``np.dot`` on 2-vectors
  differs from ``a0*b0 + a1*b1`` in about a quarter of cases), so it only pre-selects.
  Networks with fewer than ``_MIN_VECTOR_LANES`` lanes use the stock method.
* **Road rules** (:class:`FastRegulatedRoad`, intersection): within one ``enforce_road_rules``
  call each vehicle's ``predict_trajectory_constant_speed`` is computed once instead of once per
  vehicle pair (it depends on position, speed, lane and route, which the call does not change).
* **Scalar numpy** (:class:`FastIDMVehicle`, :class:`FastIntersectionIDMVehicle`):
  ``IDMVehicle.act``, ``IDMVehicle.acceleration`` and ``ControlledVehicle.steering_control``
  run highway-env's own bytecode with a namespace in place of ``np`` whose ``clip`` handles
  Python/numpy float scalars in Python (:func:`scalar_clip`: numpy's comparison semantics,
  NaN and signed zeros included, returning ``np.float64`` like ``np.clip``); all other ``np``
  names are numpy's.

Nothing is patched globally: the replacements are subclasses, installed per env instance
(``_FastEnv`` swaps the road's, network's and observation's classes after each reset and maps
``other_vehicles_type`` to the fast vehicle subclass), so stock envs in the same process stay
stock. Everything is picklable and deep-copyable (``gapl.effects.rollouts.clone_env``).

**Version guard.** The exactness argument depends on highway-env's source. :data:`CHECKED_VERSION`
is the version it was checked against and :data:`SOURCE_HASHES` the SHA-256 of
``inspect.getsource`` of every function the fast paths replicate or rely on. :func:`check_version`
runs before the first fast env is built and raises :class:`FastSimUnavailable` (a
``ConfigError``) naming the mismatch if the installed version or any of those sources differ:
set ``fast_sim=False`` (recipes: ``+env.knobs.fast_sim=false``, warm-up: ``+env.fast_sim=false``)
to run stock highway-env, or re-check this module against the new source and update the guard.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import inspect
import types
import warnings
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.envs.common.observation import KinematicObservation
from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

from gapl.config import ConfigError
from gapl.envs.scenarios import IntersectionIDMVehicle

CHECKED_VERSION = "1.12.2"
"""The highway-env version whose source the fast paths were checked against."""

_PRESELECT_TOL = 1e-6
"""Closest-lane pre-selection margin [m + rad]: approximations are within ~1e-9 of the exact values."""

_MIN_VECTOR_LANES = 8
"""Networks with fewer lanes use the stock closest-lane search (numpy overhead exceeds the gain)."""

_COLLISION_MARGIN = 1e-6
"""Collision pre-check margin [m] between the vectorised distance and highway-env's bound."""


class FastSimUnavailable(ConfigError):
    """The installed highway-env is not the one the fast paths were checked against."""


# ----------------------------------------------------------------------------- version guard
def _guarded() -> dict[str, Any]:
    """The highway-env functions whose source the fast paths replicate or rely on."""
    return {
        "KinematicObservation.observe": KinematicObservation.observe,
        "KinematicObservation.normalize_obs": KinematicObservation.normalize_obs,
        "Vehicle.to_dict": Vehicle.to_dict,
        "RoadObject.to_dict": RoadObject.to_dict,
        "RoadObject.direction": RoadObject.direction.fget,
        "Vehicle.velocity": Vehicle.velocity.fget,
        "Road.act": Road.act,
        "Road.step": Road.step,
        "RegulatedRoad.step": RegulatedRoad.step,
        "Road.neighbour_vehicles": Road.neighbour_vehicles,
        "RoadObject.handle_collisions": RoadObject.handle_collisions,
        "RoadObject._is_colliding": RoadObject._is_colliding,
        "Vehicle.act": Vehicle.act,
        "ControlledVehicle.act": ControlledVehicle.act,
        "ControlledVehicle.follow_road": ControlledVehicle.follow_road,
        "IDMVehicle.act": IDMVehicle.act,
        "IDMVehicle.acceleration": IDMVehicle.acceleration,
        "IDMVehicle.change_lane_policy": IDMVehicle.change_lane_policy,
        "IDMVehicle.mobil": IDMVehicle.mobil,
        "ControlledVehicle.steering_control": ControlledVehicle.steering_control,
        "ControlledVehicle.predict_trajectory_constant_speed": ControlledVehicle.predict_trajectory_constant_speed,
        "Vehicle.predict_trajectory_constant_speed": Vehicle.predict_trajectory_constant_speed,
        "RegulatedRoad.enforce_road_rules": RegulatedRoad.enforce_road_rules,
        "RegulatedRoad.is_conflict_possible": RegulatedRoad.is_conflict_possible,
        "RoadNetwork.get_closest_lane_index": RoadNetwork.get_closest_lane_index,
        "RoadNetwork.add_lane": RoadNetwork.add_lane,
        "AbstractLane.distance_with_heading": AbstractLane.distance_with_heading,
        "AbstractLane.local_angle": AbstractLane.local_angle,
        "StraightLane.local_coordinates": StraightLane.local_coordinates,
        "StraightLane.heading_at": StraightLane.heading_at,
        "SineLane.local_coordinates": SineLane.local_coordinates,
        "SineLane.heading_at": SineLane.heading_at,
        "CircularLane.local_coordinates": CircularLane.local_coordinates,
        "CircularLane.heading_at": CircularLane.heading_at,
        "utils.wrap_to_pi": utils.wrap_to_pi,
        "utils.lmap": utils.lmap,
    }


def source_hashes() -> dict[str, str]:
    """SHA-256 (first 16 hex digits) of ``inspect.getsource`` of each guarded function, as installed."""
    return {name: hashlib.sha256(inspect.getsource(fn).encode()).hexdigest()[:16] for name, fn in _guarded().items()}


SOURCE_HASHES: dict[str, str] = {
    "KinematicObservation.observe": "bc4a7a71c6c3a8ee",
    "KinematicObservation.normalize_obs": "6129829ad0668591",
    "Vehicle.to_dict": "9196357e8d9ad247",
    "RoadObject.to_dict": "ed4d3778d2d84c34",
    "RoadObject.direction": "a4c77726611faa88",
    "Vehicle.velocity": "8306b4e7bb130034",
    "Road.act": "ce0167736a7ff43f",
    "Road.step": "f8751851df05287f",
    "RegulatedRoad.step": "44951c619af6090e",
    "Road.neighbour_vehicles": "6401966dd2bc7350",
    "RoadObject.handle_collisions": "22d09daae961356d",
    "RoadObject._is_colliding": "0855e4f7e45cfac5",
    "Vehicle.act": "fdb4fe0b64f7e4eb",
    "ControlledVehicle.act": "0112c74c240362c5",
    "ControlledVehicle.follow_road": "64dcd58fe8bf5f73",
    "IDMVehicle.act": "c0f254a624d328a2",
    "IDMVehicle.acceleration": "39b9ba61a36409b0",
    "IDMVehicle.change_lane_policy": "fd17bcecf4e9a6d3",
    "IDMVehicle.mobil": "b5735ff10b6cde58",
    "ControlledVehicle.steering_control": "43c0c692d1dee36c",
    "ControlledVehicle.predict_trajectory_constant_speed": "4039d47111fcc524",
    "Vehicle.predict_trajectory_constant_speed": "42c6db81a43d3c2b",
    "RegulatedRoad.enforce_road_rules": "5400868611449615",
    "RegulatedRoad.is_conflict_possible": "e1afba96e3f9b2cf",
    "RoadNetwork.get_closest_lane_index": "c096c36847553fd0",
    "RoadNetwork.add_lane": "732825c97b52c12c",
    "AbstractLane.distance_with_heading": "d3bfb2b18b4589ad",
    "AbstractLane.local_angle": "7b7f68bcde031101",
    "StraightLane.local_coordinates": "cc85099a835712ba",
    "StraightLane.heading_at": "40d21b3b5c900fc8",
    "SineLane.local_coordinates": "235d405048854765",
    "SineLane.heading_at": "97a0a1c128de40a7",
    "CircularLane.local_coordinates": "e4af601b09c668fd",
    "CircularLane.heading_at": "5d696b860219de4e",
    "utils.wrap_to_pi": "603d745ca127a314",
    "utils.lmap": "ed6e74b005122a31",
}
"""Source hashes of the guarded functions in highway-env :data:`CHECKED_VERSION` (see :func:`source_hashes`)."""

_checked = False


def check_version(installed: str | None = None, hashes: dict[str, str] | None = None) -> None:
    """Raise :class:`FastSimUnavailable` unless highway-env is the checked version with the checked source.

    Args:
        installed: the highway-env version to check (default: the installed distribution's).
        hashes: the source hashes to check (default: :func:`source_hashes` of the installed code).
    """
    global _checked
    defaults = installed is None and hashes is None
    if _checked and defaults:
        return
    installed = importlib.metadata.version("highway-env") if installed is None else installed
    fix = ("set fast_sim=False (recipes: +env.knobs.fast_sim=false; warm-up: +env.fast_sim=false) to run stock "
           "highway-env, or re-check gapl/envs/fast_sim.py against the new source and update CHECKED_VERSION and "
           "SOURCE_HASHES")
    if installed != CHECKED_VERSION:
        raise FastSimUnavailable(
            f"fast_sim: highway-env {installed} is installed, but gapl.envs.fast_sim was checked against "
            f"highway-env {CHECKED_VERSION}; {fix}")
    hashes = source_hashes() if hashes is None else hashes
    changed = sorted(k for k in SOURCE_HASHES if hashes.get(k) != SOURCE_HASHES[k])
    if changed:
        raise FastSimUnavailable(
            f"fast_sim: the source of highway-env {installed} differs from the checked one in {changed}; {fix}")
    if defaults:
        _checked = True


# ----------------------------------------------------------------------------- scalar numpy
_FLOATS = (float, np.float64)
_BOUNDS = (int, float, np.float64, np.int64)


def scalar_clip(a, a_min, a_max, out=None, **kwargs):
    """``np.clip`` with a Python fast path for a float scalar and scalar bounds (same value and type)."""
    if type(a) in _FLOATS and type(a_min) in _BOUNDS and type(a_max) in _BOUNDS and out is None and not kwargs:
        x = float(a)
        m = x if (x != x or x >= a_min) else float(a_min)
        return np.float64(m if (m != m or m <= a_max) else float(a_max))
    return np.clip(a, a_min, a_max, out=out, **kwargs)


def _code_names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def _with_scalar_numpy(func):
    """A copy of ``func`` (same bytecode, defaults and closure) whose global ``np`` has :func:`scalar_clip`."""
    namespace = types.SimpleNamespace()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in _code_names(func.__code__):
            if hasattr(np, name):
                setattr(namespace, name, getattr(np, name))
    namespace.clip = scalar_clip
    new_globals = dict(func.__globals__)
    new_globals["np"] = namespace
    fast = types.FunctionType(func.__code__, new_globals, func.__name__, func.__defaults__, func.__closure__)
    fast.__kwdefaults__ = func.__kwdefaults__
    fast.__doc__ = func.__doc__
    fast.__qualname__ = func.__qualname__
    return fast


class _FastIDMMixin:
    """IDM/MOBIL with :func:`scalar_clip` in its scalar ``np.clip`` calls (bytecode unchanged)."""

    act = _with_scalar_numpy(IDMVehicle.act)
    acceleration = _with_scalar_numpy(IDMVehicle.acceleration)
    steering_control = _with_scalar_numpy(ControlledVehicle.steering_control)


class FastIDMVehicle(_FastIDMMixin, IDMVehicle):
    """``IDMVehicle`` with the scalar fast paths of :class:`_FastIDMMixin`."""


class FastIntersectionIDMVehicle(_FastIDMMixin, IntersectionIDMVehicle):
    """``gapl.envs.scenarios.IntersectionIDMVehicle`` with the scalar fast paths (takes the class writes too)."""


_VEHICLE_TYPES = {
    "highway_env.vehicle.behavior.IDMVehicle": f"{__name__}.FastIDMVehicle",
    "gapl.envs.scenarios.IntersectionIDMVehicle": f"{__name__}.FastIntersectionIDMVehicle",
}
"""``other_vehicles_type`` -> its fast subclass; other types are kept as configured."""


# ----------------------------------------------------------------------------- observation
_FAST_FEATURES = frozenset({"presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h"})
_RELATIVE = ("x", "y", "vx", "vy")


def _vehicle_row(v: Any, features: list[str]) -> list[Any]:
    """The ``features`` of ``Vehicle.to_dict`` (no origin): the same property values."""
    out = []
    velocity = direction = None
    for f in features:
        if f == "presence":
            out.append(1)
        elif f == "x":
            out.append(v.position[0])
        elif f == "y":
            out.append(v.position[1])
        elif f in ("vx", "vy"):
            velocity = v.velocity if velocity is None else velocity
            out.append(velocity[0] if f == "vx" else velocity[1])
        elif f == "heading":
            out.append(v.heading)
        else:  # cos_h, sin_h
            direction = v.direction if direction is None else direction
            out.append(direction[0] if f == "cos_h" else direction[1])
    return out


def _object_row(o: Any, features: list[str]) -> list[Any]:
    """The ``features`` of ``RoadObject.to_dict`` (no origin); ``heading`` is absent there (NaN, as pandas fills)."""
    values = {"presence": 1, "x": o.position[0], "y": o.position[1], "vx": 0.0, "vy": 0.0}
    out = []
    for f in features:
        if f in values:
            out.append(values[f])
        elif f == "cos_h":
            out.append(np.cos(o.heading))
        elif f == "sin_h":
            out.append(np.sin(o.heading))
        else:
            out.append(np.nan)
    return out


def _row(v: Any, features: list[str]) -> list[Any] | None:
    to_dict = type(v).to_dict
    if to_dict is Vehicle.to_dict:
        return _vehicle_row(v, features)
    if to_dict is RoadObject.to_dict:
        return _object_row(v, features)
    return None


class FastKinematicObservation(KinematicObservation):
    """``KinematicObservation`` whose ``observe`` builds the array with numpy (same float operations)."""

    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape)
        features = list(self.features)
        if not _FAST_FEATURES.issuperset(features):
            return KinematicObservation.observe(self)
        observer = self.observer_vehicle
        ego_row = _row(observer, features)
        if ego_row is None:
            return KinematicObservation.observe(self)
        rows = [ego_row]
        close_vehicles = self.env.road.close_objects_to(
            observer,
            self.env.PERCEPTION_DISTANCE,
            count=self.vehicles_count - 1,
            see_behind=self.see_behind,
            sort=self.order == "sorted",
            vehicles_only=not self.include_obstacles,
        )
        if close_vehicles:
            origin = observer if not self.absolute else None
            if origin is not None:  # Vehicle.to_dict subtracts origin.to_dict()'s x, y, vx, vy
                origin_values = dict(zip(_RELATIVE, _row(origin, list(_RELATIVE)), strict=True))
                relative = [(j, origin_values[f]) for j, f in enumerate(features) if f in origin_values]
            for v in close_vehicles[-self.vehicles_count + 1:]:
                row = _row(v, features)
                if row is None:
                    return KinematicObservation.observe(self)
                if origin is not None:
                    for j, value in relative:
                        row[j] -= value
                rows.append(row)
        columns = [np.array([r[j] for r in rows]) for j in range(len(features))]
        columns = [c.astype(np.float64) if c.dtype != np.float64 and c.dtype.kind in "iub" else c for c in columns]
        if self.normalize:
            self._normalize_columns(features, columns)
        data = np.stack(columns, axis=1) if columns else np.zeros((len(rows), 0))
        if data.shape[0] < self.vehicles_count:
            data = np.concatenate([data, np.zeros((self.vehicles_count - data.shape[0], len(features)))])
        obs = data.copy()
        if self.order == "shuffled":
            self.env.np_random.shuffle(obs[1:])
        return obs.astype(self.space().dtype)

    def _normalize_columns(self, features: list[str], columns: list[np.ndarray]) -> None:
        """``normalize_obs`` on float64 columns: its lazy ``features_range`` and its ``lmap`` + clip per feature."""
        if not self.features_range:
            assert self.env.road is not None
            side_lanes = self.env.road.network.all_side_lanes(self.observer_vehicle.lane_index)
            self.features_range = {
                "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
                "y": [
                    -AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                    AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                ],
                "vx": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
                "vy": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
            }
        for feature, f_range in self.features_range.items():
            if feature in features:
                j = features.index(feature)
                columns[j] = utils.lmap(columns[j], [f_range[0], f_range[1]], [-1, 1])
                if self.clip:
                    columns[j] = np.clip(columns[j], -1, 1)


# ----------------------------------------------------------------------------- road
class FastRoad(Road):
    """``Road`` with a lane-occupancy cache for ``neighbour_vehicles`` inside ``act()`` and a vectorised
    collision pre-check in ``step()``."""

    _gapl_occupancy: dict[int, tuple[list[tuple[Any, float]], dict[int, float]]] | None = None

    def act(self) -> None:
        self._gapl_occupancy = {}
        try:
            super().act()
        finally:
            self._gapl_occupancy = None

    def _lane_occupancy(self, lane: AbstractLane) -> tuple[list[tuple[Any, float]], dict[int, float]]:
        """(on-lane objects with their ``s`` in ``vehicles + objects`` order, ``s`` of every object by id)."""
        occ = self._gapl_occupancy
        key = id(lane)
        found = occ.get(key)
        if found is None:
            on, s_of = [], {}
            for v in self.vehicles + self.objects:
                if isinstance(v, Landmark):
                    continue
                s_v, lat_v = lane.local_coordinates(v.position)
                s_of[id(v)] = s_v
                if lane.on_lane(v.position, s_v, lat_v, margin=1):
                    on.append((v, s_v))
            found = occ[key] = (on, s_of)
        return found

    def neighbour_vehicles(self, vehicle, lane_index=None):
        if self._gapl_occupancy is None or self.neighbour_vehicles_connected_lanes:
            return Road.neighbour_vehicles(self, vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        on, s_of = self._lane_occupancy(lane)
        s = s_of.get(id(vehicle))  # ids are unique among live objects: this is the vehicle's own s
        if s is None:
            s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for v, s_v in on:
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        return v_front, v_rear

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        vehicles, objects = self.vehicles, self.objects
        n, m = len(vehicles), len(objects)
        if n + m < 2:
            return
        everything = vehicles + objects
        pos = np.array([o.position for o in everything], dtype=np.float64).reshape(-1, 2)
        diag = np.array([o.diagonal for o in everything], dtype=np.float64)
        speed = np.array([float(v.speed) for v in vehicles], dtype=np.float64)
        dist = np.sqrt(((pos[:n, None, :] - pos[None, :, :]) ** 2).sum(axis=-1))  # [n, n + m]
        bound = (diag[:n, None] + diag[None, :]) / 2 + (speed * dt)[:, None]
        near = ~(dist > bound + _COLLISION_MARGIN)  # NaN -> near: the stock check decides
        for i, j in zip(*np.nonzero(near), strict=True):  # row-major: stock pair order
            if j > i:
                vehicles[i].handle_collisions(everything[j], dt)


class FastRegulatedRoad(RegulatedRoad, FastRoad):
    """``RegulatedRoad`` (intersection) with the road fast paths and per-call trajectory predictions.

    The MRO is ``FastRegulatedRoad, RegulatedRoad, FastRoad, Road``: ``RegulatedRoad.step`` counts
    its steps and enforces the rules, then its ``super().step`` is :meth:`FastRoad.step`.
    """

    _gapl_predictions: dict[int, tuple[Any, Any]] | None = None

    def enforce_road_rules(self) -> None:
        self._gapl_predictions = {}
        try:
            super().enforce_road_rules()
        finally:
            self._gapl_predictions = None

    def is_conflict_possible(self, v1, v2, horizon: int = 3, step: float = 0.25) -> bool:
        cache = self._gapl_predictions
        if cache is None or horizon != 3 or step != 0.25:
            return RegulatedRoad.is_conflict_possible(v1, v2, horizon, step)
        times = None
        predictions = []
        for v in (v1, v2):
            found = cache.get(id(v))
            if found is None:
                times = np.arange(step, horizon, step) if times is None else times
                found = cache[id(v)] = v.predict_trajectory_constant_speed(times)
            predictions.append(found)
        (positions_1, headings_1), (positions_2, headings_2) = predictions
        # the loop of RegulatedRoad.is_conflict_possible
        for position_1, heading_1, position_2, heading_2 in zip(
            positions_1, headings_1, positions_2, headings_2, strict=False
        ):
            if np.linalg.norm(position_2 - position_1) > v1.LENGTH:
                continue
            if utils.rotated_rectangles_intersect(
                (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
                (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
            ):
                return True


_ROAD_TYPES = {Road: FastRoad, RegulatedRoad: FastRegulatedRoad}


# ----------------------------------------------------------------------------- closest lane
class _LaneTable:
    """The network's lanes in ``get_closest_lane_index`` order, with the parameters for the approximation."""

    def __init__(self, network: RoadNetwork):
        self.indexes, self.lanes = [], []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
        straight = [i for i, l in enumerate(self.lanes) if type(l) in (StraightLane, SineLane)]
        circular = [i for i, l in enumerate(self.lanes) if type(l) is CircularLane]
        self.other = np.array(sorted(set(range(len(self.lanes))) - set(straight) - set(circular)), dtype=np.int64)
        self.s_idx = np.array(straight, dtype=np.int64)
        ls = [self.lanes[i] for i in straight]
        self.s_start = np.array([l.start for l in ls], dtype=np.float64).reshape(-1, 2)
        self.s_dir = np.array([l.direction for l in ls], dtype=np.float64).reshape(-1, 2)
        self.s_lat = np.array([l.direction_lateral for l in ls], dtype=np.float64).reshape(-1, 2)
        self.s_len = np.array([l.length for l in ls], dtype=np.float64)
        self.s_heading = np.array([l.heading for l in ls], dtype=np.float64)
        self.s_amp = np.array([getattr(l, "amplitude", 0.0) for l in ls], dtype=np.float64)
        self.s_puls = np.array([getattr(l, "pulsation", 0.0) for l in ls], dtype=np.float64)
        self.s_phase = np.array([getattr(l, "phase", 0.0) for l in ls], dtype=np.float64)
        self.c_idx = np.array(circular, dtype=np.int64)
        lc = [self.lanes[i] for i in circular]
        self.c_center = np.array([l.center for l in lc], dtype=np.float64).reshape(-1, 2)
        self.c_radius = np.array([l.radius for l in lc], dtype=np.float64)
        self.c_start = np.array([l.start_phase for l in lc], dtype=np.float64)
        self.c_dir = np.array([l.direction for l in lc], dtype=np.float64)
        self.c_len = np.array([l.length for l in lc], dtype=np.float64)

    def candidates(self, position: np.ndarray, heading: float) -> list[int] | None:
        """Lane positions (ascending) that may hold the exact minimum; ``None``: use the stock search."""
        approx = np.full(len(self.lanes), np.inf)
        always = [self.other]
        px, py = float(position[0]), float(position[1])
        if len(self.s_idx):
            dx, dy = px - self.s_start[:, 0], py - self.s_start[:, 1]
            s = dx * self.s_dir[:, 0] + dy * self.s_dir[:, 1]
            r = dx * self.s_lat[:, 0] + dy * self.s_lat[:, 1]
            arg = self.s_puls * s + self.s_phase
            r = r - self.s_amp * np.sin(arg)
            lane_heading = self.s_heading + np.arctan(self.s_amp * self.s_puls * np.cos(arg))
            angle = np.abs((heading - lane_heading + np.pi) % (2 * np.pi) - np.pi)
            approx[self.s_idx] = np.abs(r) + np.maximum(s - self.s_len, 0) + np.maximum(-s, 0) + angle
        if len(self.c_idx):
            dx, dy = px - self.c_center[:, 0], py - self.c_center[:, 1]
            wrapped = (np.arctan2(dy, dx) - self.c_start + np.pi) % (2 * np.pi) - np.pi
            s = self.c_dir * wrapped * self.c_radius
            lat = self.c_dir * (self.c_radius - np.hypot(dx, dy))
            lane_heading = self.c_dir * s / self.c_radius + self.c_start + np.pi / 2 * self.c_dir
            angle = np.abs((heading - lane_heading + np.pi) % (2 * np.pi) - np.pi)
            d = np.abs(lat) + np.maximum(s - self.c_len, 0) + np.maximum(-s, 0) + angle
            cut = np.abs(wrapped) > np.pi - 1e-6  # the stock wrap may land on the other side
            always.append(self.c_idx[cut])
            d[cut] = np.inf
            approx[self.c_idx] = d
        finite = approx[np.isfinite(approx)]
        if np.isnan(approx).any() or not len(finite):
            return None
        best = finite.min()
        keep = np.nonzero(approx <= best + _PRESELECT_TOL * (1.0 + abs(best)))[0]
        return sorted(set(keep.tolist()).union(*(a.tolist() for a in always)))


class FastRoadNetwork(RoadNetwork):
    """``RoadNetwork`` whose ``get_closest_lane_index`` pre-selects lanes with numpy (exact result)."""

    _gapl_table: _LaneTable | None = None

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        self._gapl_table = None
        super().add_lane(_from, _to, lane)

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None):
        if heading is None:
            return RoadNetwork.get_closest_lane_index(self, position, heading)
        table = self._gapl_table
        if table is None:
            table = self._gapl_table = _LaneTable(self)
        if len(table.lanes) < _MIN_VECTOR_LANES:
            return RoadNetwork.get_closest_lane_index(self, position, heading)
        candidates = table.candidates(position, heading)
        if candidates is None:
            return RoadNetwork.get_closest_lane_index(self, position, heading)
        best_i = best_d = None
        for i in candidates:
            d = table.lanes[i].distance_with_heading(position, heading)
            if d != d:
                return RoadNetwork.get_closest_lane_index(self, position, heading)
            if best_d is None or d < best_d:
                best_i, best_d = i, d
        return table.indexes[best_i]


# ----------------------------------------------------------------------------- envs
def accelerate(core: Any) -> None:
    """Install the fast classes on a reset highway-env env's road, network and observation (idempotent)."""
    road = getattr(core, "road", None)
    if road is not None:
        fast_road = _ROAD_TYPES.get(type(road))
        if fast_road is not None:
            road.__class__ = fast_road
        if type(road.network) is RoadNetwork:
            road.network.__class__ = FastRoadNetwork
    obs = getattr(core, "observation_type", None)
    if type(obs) is KinematicObservation:
        obs.__class__ = FastKinematicObservation


class _FastEnv:
    """Env mixin: fast vehicle type, and the fast road/network/observation classes after every reset."""

    def configure(self, config: dict) -> None:
        super().configure(config)
        vtype = self.config.get("other_vehicles_type")
        if vtype in _VEHICLE_TYPES:
            self.config["other_vehicles_type"] = _VEHICLE_TYPES[vtype]

    def define_spaces(self) -> None:
        super().define_spaces()
        accelerate(self)

    def _reset(self) -> None:
        super()._reset()
        accelerate(self)


class FastHighwayEnv(_FastEnv, HighwayEnv):
    """``highway-v0`` with the fast paths."""


class FastHighwayEnvFast(_FastEnv, HighwayEnvFast):
    """``highway-fast-v0`` with the fast paths."""


class FastMergeEnv(_FastEnv, MergeEnv):
    """``merge-v0`` with the fast paths."""


class FastRoundaboutEnv(_FastEnv, RoundaboutEnv):
    """``roundabout-v0`` with the fast paths."""


class FastIntersectionEnv(_FastEnv, IntersectionEnv):
    """``intersection-v0`` with the fast paths."""


FAST_ENVS: dict[str, type] = {
    "highway-v0": FastHighwayEnv,
    "highway-fast-v0": FastHighwayEnvFast,
    "merge-v0": FastMergeEnv,
    "roundabout-v0": FastRoundaboutEnv,
    "intersection-v0": FastIntersectionEnv,
}
"""highway-env id -> its fast env class."""


def fast_env_id(env_id: str) -> str:
    """The gymnasium id of ``env_id``'s fast twin, registered on first use (same spec otherwise).

    Raises :class:`FastSimUnavailable` if the version guard fails, ``ValueError`` for an id without a fast twin.
    """
    import gymnasium as gym

    check_version()
    if env_id not in FAST_ENVS:
        raise ValueError(f"fast_sim: no fast twin for {env_id!r}; known: {sorted(FAST_ENVS)}")
    fast_id = f"gapl/fast-{env_id}"
    if fast_id not in gym.registry:
        spec = gym.spec(env_id)
        gym.register(
            id=fast_id,
            entry_point=f"{__name__}:{FAST_ENVS[env_id].__name__}",
            max_episode_steps=spec.max_episode_steps,
            reward_threshold=spec.reward_threshold,
            nondeterministic=spec.nondeterministic,
            kwargs=dict(spec.kwargs),
        )
    return fast_id
