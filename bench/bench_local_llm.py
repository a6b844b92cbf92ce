"""Does a small local LLM carry signal? Latency and action ranking of ``local/smollm2``.

    python bench/bench_local_llm.py [--runs 6] [--model local/smollm2]

Hand-built highway scenes (the same the rule-based backend is tested on): a car right beside the
ego in the left lane with the right lane free; a close slower leader. Each run asks the model once
(n_samples = 1, temperature 0.7, no cache) through the full gapl path (prompt, litellm, JSON-
constrained decoding, validation). Reports per-call latency, valid answers, and how often the
answers rank the free lane change safer than the blocked one, and slowing down safer than
accelerating behind the leader. The rule-based backend's answers are shown for reference.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main():
    import numpy as np
    from test_llm_evaluator import scene_data

    from gapl.actions import ACTION_INDEX
    from gapl.llm.evaluator import LLMConfig, LLMEffectEvaluator

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=6)
    p.add_argument("--model", default="local/smollm2")
    a = p.parse_args()
    L, R, F, S = (ACTION_INDEX[n] for n in ("LANE_LEFT", "LANE_RIGHT", "FASTER", "SLOWER"))
    scenes = {
        "blocked left, free right": (scene_data([(100, 4, 25, 0), (1, -4, 0, 0)]), lambda e: e[R, 1] < e[L, 1]),
        "close slower leader": (scene_data([(100, 4, 25, 0), (20, 0, -3, 0)], can_lane_left=False,
                                           can_lane_right=False), lambda e: e[S, 1] < e[F, 1]),
    }
    print("| backend | scene | valid | sensible ranking (crash) | crash per action L/IDLE/R/F/S (mean) | s/call |")
    print("|---|---|---|---|---|---|")
    for model in ("gapl-rules/v1", a.model):
        runs = 1 if model.startswith("gapl-rules") else a.runs
        ev = LLMEffectEvaluator(LLMConfig(model=model, n_samples=1, cache_path=None, max_tokens=400, parse_retries=0))
        for name, (data, sensible) in scenes.items():
            valid, good, crashes, times = 0, 0, [], []
            for _ in range(runs):
                t = time.perf_counter()
                e, ok = ev.evaluate([data], 10)
                times.append(time.perf_counter() - t)
                if ok[0]:
                    valid += 1
                    good += int(sensible(e[0]))
                    crashes.append(e[0][:, 1])
            c = np.mean(crashes, axis=0) if crashes else np.full(5, np.nan)
            print(f"| {ev.config.backend} | {name} | {valid}/{runs} | {good}/{valid} | "
                  f"{' / '.join(f'{x:.2f}' for x in c)} | {np.mean(times):.2f} |", flush=True)
        print(f"<!-- {model}: {ev.counters.as_dict()} -->")
        ev.close()


if __name__ == "__main__":
    main()
