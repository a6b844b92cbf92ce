"""Episode videos with the effects panel (gapl.video), rendered headless."""

import numpy as np
import pytest

from gapl.actions import ACTION_INDEX, N_ACTIONS
from gapl.video import (
    BACKGROUND,
    GROUNDER_COLOUR,
    HIGHLIGHT,
    LLM_COLOUR,
    PANEL_HEIGHT,
    PANEL_WIDTH,
    EpisodeRecorder,
    StepAnnotation,
    bar_box,
    column_scales,
    enable_rendering,
    frame_size,
    render_panel,
)

# a fixed effect table: reward, crash, energy, comfort per action (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER)
LLM = np.array([[0.2, 0.9, 0.1, 0.3], [0.5, 0.1, 0.2, 0.1], [-0.4, 0.0, 0.1, 0.3], [1.0, 0.5, 0.8, 0.4],
                [0.1, 0.0, -0.2, 0.2]])
GRO = LLM[::-1] * 0.5


class FixedPsi:
    def psi(self, effects):
        return effects[:, 0] - effects[:, 1]


def centre(box):
    x0, y0, x1, y1 = box
    return (y0 + y1) // 2, (x0 + x1) // 2


def test_panel_draws_the_fixed_effect_table_in_the_source_colours():
    ann = StepAnnotation(step=7, speed=23.5, action=ACTION_INDEX["FASTER"], llm=LLM, grounder=GRO,
                         psi_llm=FixedPsi().psi(LLM), psi_grounder=FixedPsi().psi(GRO))
    img = render_panel(ann)
    assert img.shape == (PANEL_HEIGHT, PANEL_WIDTH, 3) and img.dtype == np.uint8
    scales = column_scales(ann)
    np.testing.assert_allclose(scales, np.abs(np.concatenate([LLM, GRO])).max(0))
    for i in range(N_ACTIONS):
        for j in range(4):
            for source, table, colour in (("llm", LLM, LLM_COLOUR), ("grounder", GRO, GROUNDER_COLOUR)):
                box = bar_box(i, j, source, table[i, j], scales[j])
                if box[2] - box[0] >= 2:  # a bar of visible length
                    assert tuple(img[centre(box)]) == colour, (i, j, source)
    # the largest value of a column fills half the column; a negative value extends to the left
    x0, _, x1, _ = bar_box(ACTION_INDEX["FASTER"], 0, "llm", 1.0, scales[0])
    x0n, _, x1n, _ = bar_box(ACTION_INDEX["LANE_RIGHT"], 0, "llm", -0.4, scales[0])
    assert x1 - x0 > x1n - x0n > 0 and x1n == x0 and x0n < x0
    # the taken action's row is highlighted, the others are not
    y_taken = bar_box(ACTION_INDEX["FASTER"], 0, "llm", 0, 1)[1] - 3
    y_other = bar_box(ACTION_INDEX["IDLE"], 0, "llm", 0, 1)[1] - 3
    assert tuple(img[y_taken, PANEL_WIDTH - 3]) == HIGHLIGHT and tuple(img[y_other, PANEL_WIDTH - 3]) == BACKGROUND
    # psi is drawn as text in the source colours; a planner without effects gets no bars at all
    assert (img == LLM_COLOUR).all(-1).sum() > 200
    plain = render_panel(StepAnnotation(step=0, speed=20.0, action=1))
    assert not (plain == LLM_COLOUR).all(-1).any() and not (plain == GROUNDER_COLOUR).all(-1).any()
    assert (plain != BACKGROUND).any(-1).sum() > 100  # the header text and the action list


class FixedEffectsPlanner:
    """A planner exposing the fixed table as the effects it used; drives IDLE, SLOWER, IDLE, ..."""

    grounder = FixedPsi()

    def __init__(self):
        self.n = 0

    def clear_effects_used(self):
        pass

    def effects_used(self):
        return {"llm": LLM, "llm_valid": True, "grounder": GRO}

    def act(self, env, obs, info):
        self.n += 1
        return ACTION_INDEX["SLOWER"] if self.n % 2 == 0 else ACTION_INDEX["IDLE"]


@pytest.mark.parametrize("scenario", ["highway", "merge", "roundabout", "intersection"])
def test_headless_five_step_video_decodes_with_expected_frames_and_panel(tmp_path, monkeypatch, scenario):
    import imageio.v2 as imageio

    from gapl.envs import make_gym_env

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = make_gym_env(scenario, vehicles_count=5)
    enable_rendering(env)
    obs, info = env.reset(seed=3)
    planner = FixedEffectsPlanner()
    rec = EpisodeRecorder(env, planner, tmp_path / "ep", fps=4)
    steps = 0
    for _ in range(5):
        rec.before_decision()
        a = planner.act(env, obs, info)
        rec.decision(obs, info, a)
        obs, _, term, trunc, info = env.step(a)
        steps += 1
        if term or trunc:
            break
    out = rec.finish(info)
    road = env.unwrapped.render()
    env.close()
    assert out["frames"] == steps + 1 == 6
    reader = imageio.get_reader(out["mp4"])
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 6
    h, w = frame_size(road.shape)
    assert frames[0].shape == (h, w, 3)
    assert frames[0][: road.shape[0], : road.shape[1]].std() > 5  # the road is drawn (not a blank surface)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5  # the scene moves
    # the panel (right of the road) carries the fixed table's bars in their colours (lossy video: a tolerance)
    scales = column_scales(StepAnnotation(0, 0.0, 0, llm=LLM, grounder=GRO))
    for source, table, colour in (("llm", LLM, LLM_COLOUR), ("grounder", GRO, GROUNDER_COLOUR)):
        y, x = centre(bar_box(ACTION_INDEX["FASTER"], 2, source, table[3, 2], scales[2]))
        pixel = frames[2][y, road.shape[1] + x].astype(int)
        assert np.abs(pixel - np.array(colour)).max() < 40, (source, pixel)
    gif = imageio.mimread(out["gif"])
    assert len(gif) == 6 and (tmp_path / "ep.gif").stat().st_size < 400_000
