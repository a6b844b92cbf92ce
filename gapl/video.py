"""Episode videos with the effects drawn beside the road (``recipes/evaluate.py video=true``,
``eval.video=true`` in ``recipes/gapl_ppo.py``; ``docs/logging.md``).

Frames come from highway-env's ``rgb_array`` render, headless (``SDL_VIDEODRIVER=dummy``,
offscreen surfaces; no display, no window; highway-env's own switch that stops drawing under the
dummy driver is turned back on for the viewer). Each frame is the road image with a panel of
:data:`PANEL_WIDTH` pixels on its right (:func:`compose_frame`):

* the step, the ego speed and the action taken at that state;
* for each of the 5 meta-actions, the LLM's (blue, upper bar) and the grounder's (orange, lower
  bar) effects -- reward, crash probability, energy, comfort -- as signed bars from each column's
  centre, scaled per frame by the largest absolute value of that column (shown in its header), and
  psi of each source (:func:`gapl.decision.utility.psi` with the grounder's warm-up statistics);
* the taken action's row highlighted. A planner without effects (``idm_mobil``, ``random``) gets
  the step, speed and action only.

A video has one frame per decision (the state the decision was made in, with the effects and the
action of that decision) and one last frame of the end state: ``steps + 1`` frames. It is written
as MP4 (H.264 through ``imageio-ffmpeg``'s bundled ffmpeg) and, optionally, a small GIF for docs
(every ``gif_every``-th frame at ``gif_scale``, Pillow).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gapl.actions import ACTION_NAMES, N_ACTIONS
from gapl.effects.functions import EFFECT_NAMES

PANEL_WIDTH = 400
"""Width [px] of the panel beside the road."""
HEADER_H = 36
COLUMN_H = 16
ROW_H = 30
PANEL_HEIGHT = HEADER_H + COLUMN_H + N_ACTIONS * ROW_H + 8
"""Height [px] the panel needs; a lower road image is padded to it."""
LABEL_W = 84
EFFECT_W = 62
PSI_W = PANEL_WIDTH - LABEL_W - len(EFFECT_NAMES) * EFFECT_W

BACKGROUND = (24, 24, 28)
TEXT = (235, 235, 235)
MUTED = (150, 150, 160)
HIGHLIGHT = (60, 60, 78)
LLM_COLOUR = (66, 133, 244)
GROUNDER_COLOUR = (244, 160, 0)
SOURCE_COLOURS = {"llm": LLM_COLOUR, "grounder": GROUNDER_COLOUR}
"""Bar colour of each effect source."""
COLUMN_LABELS = ("reward", "crash", "energy", "comfort")


@dataclass
class StepAnnotation:
    """What the panel of one frame shows.

    Attributes:
        step: decision step (0 at reset).
        speed: ego speed [m/s].
        action: index of the action taken at this state (None: the episode's end state).
        llm: the LLM's effects ``[5, 4]`` (gapl signs), or None.
        grounder: the grounder's effects ``[5, 4]``, or None.
        psi_llm: psi of ``llm`` per action ``[5]``, or None.
        psi_grounder: psi of ``grounder`` per action ``[5]``, or None.
        llm_valid: False where the LLM's answer fell back (drawn as "LLM fallback").
        note: a short text under the header (e.g. "crashed"), or "".
    """

    step: int
    speed: float
    action: int | None
    llm: np.ndarray | None = None
    grounder: np.ndarray | None = None
    psi_llm: np.ndarray | None = None
    psi_grounder: np.ndarray | None = None
    llm_valid: bool = True
    note: str = ""

    @property
    def has_effects(self) -> bool:
        return self.llm is not None or self.grounder is not None


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def bar_box(row: int, column: int, source: str, value: float, scale: float) -> tuple[int, int, int, int]:
    """Panel-pixel box ``(x0, y0, x1, y1)`` (inclusive) of the bar of ``value`` for action ``row``,
    effect ``column`` and ``source`` (``llm`` or ``grounder``) at column scale ``scale``."""
    x_mid = LABEL_W + column * EFFECT_W + EFFECT_W // 2
    half = EFFECT_W // 2 - 3
    length = int(round(abs(value) / max(scale, 1e-9) * half))
    y_top = HEADER_H + COLUMN_H + row * ROW_H + (5 if source == "llm" else 16)
    x0, x1 = (x_mid, x_mid + length) if value >= 0 else (x_mid - length, x_mid)
    return x0, y_top, x1, y_top + 8


def column_scales(annotation: StepAnnotation) -> np.ndarray:
    """Per effect column, the largest absolute value over both sources (the bars' full length)."""
    tables = [t for t in (annotation.llm, annotation.grounder) if t is not None]
    if not tables:
        return np.ones(len(EFFECT_NAMES))
    return np.maximum(np.abs(np.concatenate([np.asarray(t, dtype=np.float64) for t in tables])).max(0), 1e-6)


def render_panel(annotation: StepAnnotation, height: int = PANEL_HEIGHT) -> np.ndarray:
    """The panel as an ``[height, PANEL_WIDTH, 3]`` uint8 image (``height >= PANEL_HEIGHT``)."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (PANEL_WIDTH, max(height, PANEL_HEIGHT)), BACKGROUND)
    draw = ImageDraw.Draw(img)
    big, small = _font(13), _font(11)
    taken = ACTION_NAMES[annotation.action] if annotation.action is not None else "(end)"
    draw.text((6, 4), f"step {annotation.step}   {annotation.speed:5.1f} m/s   action {taken}", fill=TEXT, font=big)
    if annotation.has_effects:
        x = 6
        for name, label in (("llm", "LLM" + ("" if annotation.llm_valid else " fallback")), ("grounder", "grounder")):
            if (annotation.llm if name == "llm" else annotation.grounder) is None:
                continue
            draw.rectangle((x, 23, x + 9, 31), fill=SOURCE_COLOURS[name])
            draw.text((x + 13, 21), label, fill=TEXT, font=small)
            x += 110
        if annotation.note:
            draw.text((x, 21), annotation.note, fill=MUTED, font=small)
    elif annotation.note:
        draw.text((6, 21), annotation.note, fill=MUTED, font=small)
    scales = column_scales(annotation)
    y_cols = HEADER_H
    if annotation.has_effects:
        for j, label in enumerate(COLUMN_LABELS):
            draw.text((LABEL_W + j * EFFECT_W + 2, y_cols), f"{label} ±{scales[j]:.2g}", fill=MUTED, font=_font(9))
        draw.text((LABEL_W + len(EFFECT_NAMES) * EFFECT_W + 4, y_cols), "psi L / G", fill=MUTED, font=_font(9))
    for i, name in enumerate(ACTION_NAMES):
        y = HEADER_H + COLUMN_H + i * ROW_H
        if annotation.action == i:
            draw.rectangle((0, y, PANEL_WIDTH - 1, y + ROW_H - 2), fill=HIGHLIGHT)
        draw.text((6, y + 8), name, fill=TEXT if annotation.action == i else MUTED, font=small)
        if not annotation.has_effects:
            continue
        for j in range(len(EFFECT_NAMES)):
            x_mid = LABEL_W + j * EFFECT_W + EFFECT_W // 2
            draw.line((x_mid, y + 3, x_mid, y + ROW_H - 5), fill=MUTED)
            for source, table in (("llm", annotation.llm), ("grounder", annotation.grounder)):
                if table is not None:
                    draw.rectangle(bar_box(i, j, source, float(table[i][j]), float(scales[j])),
                                   fill=SOURCE_COLOURS[source])
        x_psi = LABEL_W + len(EFFECT_NAMES) * EFFECT_W + 4
        for k, values in enumerate((annotation.psi_llm, annotation.psi_grounder)):
            if values is not None:
                draw.text((x_psi, y + 3 + 12 * k), f"{float(values[i]):+.2f}", font=small,
                          fill=LLM_COLOUR if k == 0 else GROUNDER_COLOUR)
    return np.asarray(img, dtype=np.uint8)


def frame_size(road_shape: tuple[int, ...]) -> tuple[int, int]:
    """``(height, width)`` of a composed frame for a road image of ``road_shape`` (both even, for H.264)."""
    h = max(int(road_shape[0]), PANEL_HEIGHT)
    w = int(road_shape[1]) + PANEL_WIDTH
    return h + h % 2, w + w % 2


def compose_frame(road: np.ndarray, annotation: StepAnnotation) -> np.ndarray:
    """The road image ``[H, W, 3]`` with the panel on its right, padded to :func:`frame_size`."""
    h, w = frame_size(road.shape)
    out = np.empty((h, w, 3), dtype=np.uint8)
    out[:] = BACKGROUND
    out[: road.shape[0], : road.shape[1]] = road[..., :3]
    out[:, road.shape[1]: road.shape[1] + PANEL_WIDTH] = render_panel(annotation, h)
    return out


# ------------------------------------------------------------------------------------ rendering


def enable_rendering(env: Any) -> None:
    """Make a :func:`gapl.envs.make_gym_env` env render ``rgb_array`` images offscreen, without a display."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    core = env.unwrapped
    core.render_mode = "rgb_array"
    core.config["offscreen_rendering"] = True


def road_frame(env: Any) -> np.ndarray:
    """The current road image ``[H, W, 3]`` of an env prepared by :func:`enable_rendering`."""
    core = env.unwrapped
    if core.viewer is None:
        from highway_env.envs.common.graphics import EnvViewer

        core.viewer = EnvViewer(core)
        core.viewer.enabled = True  # highway-env switches drawing off under SDL_VIDEODRIVER=dummy; offscreen needs none
    image = core.render()
    core.enable_auto_render = False  # no extra renders of the intermediate simulation frames in step()
    return np.asarray(image, dtype=np.uint8)


class VideoWriter:
    """Frames to ``<stem>.mp4`` (and ``<stem>.gif`` when ``gif``); :meth:`close` writes and returns the paths."""

    def __init__(self, stem: str | os.PathLike, *, fps: int = 4, gif: bool = True, gif_scale: float = 0.5,
                 gif_every: int = 1, gif_max_frames: int = 60):
        self.stem = Path(stem)
        self.fps, self.gif, self.gif_scale = fps, gif, gif_scale
        self.gif_every, self.gif_max_frames = max(1, gif_every), gif_max_frames
        self.frames: list[np.ndarray] = []

    def add(self, frame: np.ndarray) -> None:
        self.frames.append(frame)

    def close(self) -> dict[str, str]:
        import imageio.v2 as imageio

        self.stem.parent.mkdir(parents=True, exist_ok=True)
        mp4 = self.stem.with_suffix(".mp4")
        tmp = mp4.with_name(f".{mp4.name}.tmp.mp4")
        with imageio.get_writer(tmp, fps=self.fps, codec="libx264", macro_block_size=2, quality=7,
                                ffmpeg_log_level="error", pixelformat="yuv420p") as writer:
            for f in self.frames:
                writer.append_data(f)
        os.replace(tmp, mp4)
        paths = {"mp4": str(mp4)}
        if self.gif and self.frames:
            from PIL import Image

            picked = self.frames[:: self.gif_every][: self.gif_max_frames]
            h, w = picked[0].shape[:2]
            size = (max(2, int(w * self.gif_scale)), max(2, int(h * self.gif_scale)))
            images = [Image.fromarray(f).resize(size, Image.Resampling.LANCZOS).quantize(64, dither=Image.Dither.NONE)
                      for f in picked]
            gif = self.stem.with_suffix(".gif")
            images[0].save(gif, save_all=True, append_images=images[1:], loop=0, optimize=True,
                           duration=int(1000 * self.gif_every / self.fps))
            paths["gif"] = str(gif)
        return paths


# ------------------------------------------------------------------------------------ effects for the panel


class EffectProbe:
    """LLM and grounder effects of a state, for the panel of a planner that does not compute them
    itself (a trained GAPL policy: the effects its shaped reward was built from). Its LLM calls go
    through its own evaluator (not counted in the planner's LLM calls)."""

    def __init__(self, scenario: str, *, llm_config: Any = None, grounder: str | None = None,
                 vehicles_count: int = 10, env_knobs: dict[str, Any] | None = None, horizon: int = 10,
                 budget: Any = None):
        from gapl.evaluation.planners import _Grounder, _LLMEffects

        self.llm = _LLMEffects(scenario, llm_config, horizon, dict(env_knobs or {})) if llm_config is not None else None
        if self.llm is not None and budget is not None:
            self.llm.evaluator.budget = budget
        self.grounder = _Grounder(grounder, scenario, vehicles_count) if grounder else None

    def effects(self, obs: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {"llm": None, "llm_valid": True, "grounder": None}
        if self.llm is not None:
            out["llm"], out["llm_valid"] = self.llm.effects(obs, info)
        if self.grounder is not None:
            out["grounder"] = self.grounder.effects(obs)
        return out

    def close(self) -> None:
        if self.llm is not None:
            self.llm.evaluator.close()


def annotate(step: int, info: dict[str, Any], action: int | None, used: dict[str, Any] | None,
             psi_source: Any = None) -> StepAnnotation:
    """A :class:`StepAnnotation` from the effects ``used`` (``{"llm", "llm_valid", "grounder"}``; None:
    no effects) and ``psi_source`` (an object with ``psi(effects [5, 4]) -> [5]``, e.g. the planner's
    grounder; None: no psi shown)."""
    used = used or {}
    llm, gro = used.get("llm"), used.get("grounder")

    def psi(t):
        return None if t is None or psi_source is None else np.asarray(psi_source.psi(np.asarray(t)))

    valid = bool(used.get("llm_valid", True))
    return StepAnnotation(step=step, speed=float(info.get("speed", 0.0)), action=action,
                          llm=None if llm is None else np.asarray(llm, dtype=np.float64),
                          grounder=None if gro is None else np.asarray(gro, dtype=np.float64),
                          psi_llm=psi(llm) if valid else None, psi_grounder=psi(gro), llm_valid=valid,
                          note="crashed" if info.get("crashed") else "")


def probe_for(planner: Any, scenario: str, *, llm_config: Any = None, vehicles_count: int = 10,
              env_knobs: dict[str, Any] | None = None, budget: Any = None) -> EffectProbe | None:
    """The :class:`EffectProbe` of a trained policy planner (``ppo``/``gapl``): the run's grounder
    (``grounder.out/grounder.pt`` of its config, if the file exists) and ``llm_config`` (the LLM the
    run used: presets ``gapl``/``wo_sim``); None for every other planner (they expose their own effects)."""
    run_cfg = getattr(planner, "run_config", None)
    if run_cfg is None:
        return None
    from gapl.decision.pipeline import PRESETS

    preset = PRESETS.get(run_cfg.get("preset"))
    g = Path(str(run_cfg.get("grounder", {}).get("out", ""))) / "grounder.pt"
    grounder = str(g) if preset is not None and preset.uses_grounder and g.is_file() else None
    llm = llm_config if preset is not None and preset.uses_llm else None
    if grounder is None and llm is None:
        return None
    return EffectProbe(scenario, llm_config=llm, grounder=grounder, vehicles_count=vehicles_count,
                       env_knobs=env_knobs, horizon=int(run_cfg.get("warmup", {}).get("horizon", 10)), budget=budget)


class EpisodeRecorder:
    """Records one episode of a planner on a gym env (:func:`enable_rendering` done first).

    Per decision: :meth:`before_decision` (before ``planner.act``), then :meth:`decision` with the
    state's obs and info and the action; at the end: :meth:`finish` with the last info. The effects come from ``planner.effects_used()`` (what the
    planner computed for that decision), else from ``probe``."""

    def __init__(self, env: Any, planner: Any, stem: str | os.PathLike, *, probe: EffectProbe | None = None,
                 fps: int = 4, gif: bool = True):
        self.env, self.planner, self.probe = env, planner, probe
        self.writer = VideoWriter(stem, fps=fps, gif=gif)
        self.step = 0
        self.psi_source = getattr(planner, "grounder", None) or (probe.grounder if probe is not None else None)

    def before_decision(self) -> None:
        if hasattr(self.planner, "clear_effects_used"):
            self.planner.clear_effects_used()

    def decision(self, obs: np.ndarray, info: dict[str, Any], action: int) -> None:
        used = self.planner.effects_used() if hasattr(self.planner, "effects_used") else None
        if not (used and (used.get("llm") is not None or used.get("grounder") is not None)) and self.probe is not None:
            used = self.probe.effects(obs, info)
        self.writer.add(compose_frame(road_frame(self.env), annotate(self.step, info, int(action), used,
                                                                      self.psi_source)))
        self.step += 1

    def finish(self, info: dict[str, Any]) -> dict[str, Any]:
        self.writer.add(compose_frame(road_frame(self.env), annotate(self.step, info, None, None)))
        paths = self.writer.close()
        return {**paths, "frames": len(self.writer.frames)}


def record_policy_videos(checkpoint: str | os.PathLike, out_dir: str | os.PathLike, *, episodes: int = 1,
                         llm_config: Any = None, budget: Any = None, fps: int = 4, max_steps: int | None = None,
                         seed: int | None = None) -> list[dict[str, Any]]:
    """Videos of ``episodes`` episodes of a ``recipes/gapl_ppo.py`` checkpoint's policy (deterministic,
    through :class:`gapl.evaluation.planners.PolicyPlanner`), ``<out_dir>/eval-e<k>.mp4`` (and .gif), with the
    run's LLM (``llm_config``) and grounder effects in the panel. Env seeds: those of
    ``recipes/evaluate.py seeds=[<seed>]`` (default the run's seed). Returns one dict per video
    (paths, frames, steps, crashed, env_seed)."""
    from gapl.envs import make_gym_env
    from gapl.evaluation.planners import GAPLPlanner, load_policy_checkpoint, make_planner

    _, run_cfg = load_policy_checkpoint(checkpoint)
    scenario, e = run_cfg["scenario"], run_cfg["env"]
    env = make_gym_env(scenario, vehicles_count=e["vehicles_count"], **dict(e["knobs"]))
    enable_rendering(env)
    planner = make_planner(GAPLPlanner.name if run_cfg.get("preset") == GAPLPlanner.required_preset else "ppo",
                           scenario=scenario,
                           vehicles_count=e["vehicles_count"], env_knobs=dict(e["knobs"]), llm_config=llm_config,
                           checkpoint=str(checkpoint))
    probe = probe_for(planner, scenario, llm_config=llm_config, vehicles_count=e["vehicles_count"],
                      env_knobs=dict(e["knobs"]), budget=budget)
    seed = int(run_cfg.get("seed", 0) if seed is None else seed)
    results = []
    try:
        for ep in range(episodes):
            env_seed, planner_seed = (int(x) for x in np.random.SeedSequence([seed, ep]).generate_state(2))
            obs, info = env.reset(seed=env_seed)
            planner.reset(env, planner_seed)
            rec = EpisodeRecorder(env, planner, Path(out_dir) / f"eval-e{ep}", probe=probe, fps=fps)
            steps = 0
            while True:
                rec.before_decision()
                action = planner.act(env, obs, info)
                rec.decision(obs, info, action)
                obs, _, terminated, truncated, info = env.step(action)
                steps += 1
                if terminated or truncated or (max_steps is not None and steps >= max_steps):
                    break
            results.append({**rec.finish(info), "steps": steps, "crashed": bool(info.get("crashed")),
                            "env_seed": env_seed})
    finally:
        if probe is not None:
            probe.close()
        planner.close()
        env.close()
    return results
