"""Cost of rejecting hostile LLM answers (gapl.llm.parsing.parse_effects).

    python bench/bench_parser.py [--repeats 5] [--sizes 100000 1000000]

For each adversarial answer class and size it prints the best (and median) wall time over
``--repeats`` runs of ``parse_effects``

* with the default ``llm.max_answer_chars`` (what the evaluator does: an answer above it is
  rejected unread), and
* with no limit (the JSON scan itself over the whole answer, to show it is linear: 10x the size,
  about 10x the time, not 100x),

and the time of a valid answer behind the same junk where the scan can still find it. Before the
linear scan, 1 MB of ``{`` took 174 s and 100 KB 3.5 s (issue 13). Target: a 1 MB adversarial
answer rejected in under 50 ms.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


def classes(size: int) -> dict[str, str]:
    return {
        "'{' x n": "{" * size,
        "'[' x n": "[" * size,
        "'[1,' x n/3": "[1," * (size // 3),
        "'{' x n, then '}'": "{" * (size - 1) + "}",
        "'[' x n/2 + ']' x n/2 (deep)": "[" * (size // 2) + "]" * (size // 2),
        "'[{' x n/2, then ']'": "[{" * (size // 2 - 1) + "]",
        "'[]' x n/2": "[]" * (size // 2),
        "'{\"a\":' x n/5 (deep objects)": '{"a":' * (size // 5),
        "'[{\"a\":1},' x n/9 (deep, dense)": '[{"a":1},' * (size // 9),
        "'[{},{},{},{},{}]' tables x n/16": "[" + ",".join(["[{},{},{},{},{}]"] * (size // 16)) + "]",
    }


VALID = json.dumps([{"Action": a, "Reward": 1.0, "Crash": 0.1, "Energy": 0.2, "Comfort": -0.1, "Explanation": "x"}
                    for a in ("IDLE", "Turn-Left", "Turn-Right", "Acceleration", "Deceleration")])


def timed(fn, repeats: int) -> tuple[float, float, str]:
    """``(best [s], median [s], outcome)`` of ``repeats`` calls of ``fn``."""
    from gapl.llm.parsing import ParseError

    times, outcome = [], ""
    for _ in range(repeats):
        t = time.perf_counter()
        try:
            fn()
            outcome = "valid"
        except ParseError as err:
            outcome = "rejected" + (" (max_answer_chars)" if "max_answer_chars" in str(err) else "")
        times.append(time.perf_counter() - t)
    return min(times), statistics.median(times), outcome


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    a = p.parse_args()
    from gapl.llm.parsing import DEFAULT_MAX_ANSWER_CHARS, parse_effects

    print(f"llm.max_answer_chars default: {DEFAULT_MAX_ANSWER_CHARS}; best (median) of {a.repeats} runs\n")
    print("| answer | size [chars] | default limit [ms] | no limit: scan [ms] | outcome (no limit) |")
    print("|---|---|---|---|---|")
    worst_default = 0.0
    for size in a.sizes:
        for name, text in classes(size).items():
            d_best, d_med, _ = timed(lambda text=text: parse_effects(text, max_chars=DEFAULT_MAX_ANSWER_CHARS), a.repeats)
            s_best, s_med, outcome = timed(lambda text=text: parse_effects(text), a.repeats)
            if len(text) >= 1_000_000:
                worst_default = max(worst_default, d_med)
            print(f"| {name} | {len(text)} | {1e3 * d_best:.3f} ({1e3 * d_med:.3f}) | {1e3 * s_best:.1f} "
                  f"({1e3 * s_med:.1f}) | {outcome} |")
    print("\n| valid answer behind junk | size [chars] | no limit [ms] | outcome |\n|---|---|---|---|")
    for name, text in {"plain": VALID, "after 1 MB of '{'": "{" * 1_000_000 + VALID,
                       "after 100 KB of '<think>' prose": "<think>" + "word " * 20_000 + "</think>" + VALID}.items():
        best, med, outcome = timed(lambda text=text: parse_effects(text), a.repeats)
        print(f"| {name} | {len(text)} | {1e3 * best:.2f} ({1e3 * med:.2f}) | {outcome} |")
    if worst_default:
        verdict = "under" if worst_default < 0.05 else "NOT under"
        print(f"\nslowest rejection of a 1 MB adversarial answer with the default limit (median): "
              f"{1e3 * worst_default:.3f} ms ({verdict} the 50 ms target)")


if __name__ == "__main__":
    main()
