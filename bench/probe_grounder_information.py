"""What limits the grounder: the model, the observation or the data? One run, one warm-up set.

    pip install -e '.[probe]'          # scikit-learn, for the tree model below
    python bench/probe_grounder_information.py --warmup artifacts/warmup/intersection-n10 \\
        --truth artifacts/advice/intersection-k8-l10-s1000 --grounder artifacts/grounder/intersection-n10/grounder.pt

1. **Replay.** Every episode of the warm-up set (``recipes/warmup.py``, random behaviour) is replayed from
   its reset seed with its recorded actions (:func:`gapl.effects.warmup._episode_seeds`), and each recorded
   observation is checked against the replay. At each state the script records, beside the observation
   the policy and the grounder see (``presence, x, y, vx, vy``), what they do not see: the headings
   (``cos_h, sin_h``), the other vehicles' destination directions (``cos_d, sin_d``, highway-env's
   ``observe_intentions``), both from highway-env's own ``KinematicObservation`` at the same moment and in
   the same order, and the simulator's hidden state (the ego's target speed and speed index, each
   nearby vehicle's target speed, lane, remaining route and destination).
2. **Feature sets, cross-validated.** A gradient-boosted tree model (scikit-learn's
   ``HistGradientBoosting*``, one per action) on hand-made ego-relative features of each set predicts
   the warm-up's crash label and reward; 5-fold cross-validation grouped by episode. Printed: crash
   AUC, crash Brier skill (1 - Brier / Brier of the base rate) and reward R².
3. **Against the truth set** (given ``--truth``): the tree model on the observation alone, trained on
   the whole warm-up set, against the grounder checkpoint on the truth set's K-rollout effects (crash
   and reward R², argmax-psi agreement and regret with the grounder's psi statistics), and its crash
   R² when trained on the first 25 %, 50 % and 100 % of the warm-up states.

The replay is cached in ``--out`` (``replay.npz``). The warm-up must be a ``behaviour=random`` set (the
replay draws the actions as the warm-up did). Results: ``docs/advice.md``, section "intersection".
"""

from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

EXTRA = ["cos_h", "sin_h", "cos_d", "sin_d"]
N_HIDDEN_OTHERS = 9


def _hidden(core) -> np.ndarray:
    """The ego's speed index, target speed, route length; per nearest other vehicle: target speed, lane,
    remaining route, and a destination code numbered in order of appearance within this state (zeros
    where absent)."""
    ego = core.vehicle
    others = sorted((v for v in core.road.vehicles if v is not ego),
                    key=lambda v: float(np.linalg.norm(v.position - ego.position)))[:N_HIDDEN_OTHERS]
    row = [float(getattr(ego, "speed_index", 0)), float(ego.target_speed), float(len(getattr(ego, "route", None) or []))]
    destinations = {}
    for i in range(N_HIDDEN_OTHERS):
        if i < len(others):
            v = others[i]
            route = getattr(v, "route", None) or []
            dest = route[-1][1] if route else ""
            row += [float(v.target_speed), float(v.lane_index[2]), float(len(route)),
                    float(destinations.setdefault(dest, len(destinations) + 1))]
        else:
            row += [0.0, 0.0, 0.0, 0.0]
    return np.asarray(row)


def replay(warmup: Path) -> dict[str, np.ndarray]:
    """Replay the warm-up episodes; observations checked, extended features and hidden state recorded."""
    from highway_env.envs.common.observation import KinematicObservation

    from gapl.effects.warmup import WarmupConfig, _episode_seeds, chunk_path, read_chunk
    from gapl.envs import highway_core, make_gym_env

    meta = json.loads((warmup / "meta.json").read_text())
    cfg = WarmupConfig(**meta["config"])
    if cfg.behaviour != "random":
        raise SystemExit(f"--warmup {warmup}: behaviour={cfg.behaviour!r}; the replay needs a behaviour=random set")
    env = make_gym_env(cfg.scenario, **cfg.env_kwargs())
    core = highway_core(env)
    oc = {k: v for k, v in meta["env_config"]["observation"].items() if k != "type"}
    wide = KinematicObservation(core, **{**oc, "features": list(oc["features"]) + EXTRA, "observe_intentions": True})
    xs, hs, effects, episodes = [], [], [], []
    episode = 0
    while chunk_path(warmup, episode).exists():
        chunk = read_chunk(chunk_path(warmup, episode))
        reset_seed, action_rng, _ = _episode_seeds(cfg.seed, episode)
        obs, _ = env.reset(seed=reset_seed)
        seen = {"x": wide.observe(), "h": _hidden(core)}
        for step in range(len(chunk["observation"])):
            if not np.allclose(obs, chunk["observation"][step], atol=1e-6):
                raise SystemExit(f"replay of episode {episode} step {step} differs from the recorded observation")
            xs.append(seen["x"])
            hs.append(seen["h"])
            effects.append(chunk["effects"][step])
            episodes.append(episode)
            action = int(action_rng.integers(5))
            # the intersection spawns and removes vehicles after the observation: read ours at that moment
            ot = core.observation_type
            base = type(ot).observe

            def observe(ot=ot, base=base, seen=seen):
                out = base(ot)
                seen["x"], seen["h"] = wide.observe(), _hidden(core)
                return out

            ot.observe = observe
            obs, *_ = env.step(action)
            del ot.observe
        episode += 1
    return {"x": np.stack(xs), "h": np.stack(hs), "effects": np.stack(effects), "episode": np.asarray(episodes)}


def features(obs: np.ndarray) -> np.ndarray:
    """Flattened rows, each other vehicle's (x, y, vx, vy) minus the ego's, and its distance (9 if absent)."""
    ego, present = obs[:, :1, 1:5], obs[:, 1:, :1]
    rel = (obs[:, 1:, 1:5] - ego) * present
    dist = np.where(present > 0, np.sqrt((rel[..., :2] ** 2).sum(-1, keepdims=True)), 9.0)
    return np.concatenate([obs.reshape(len(obs), -1), rel.reshape(len(obs), -1), dist.reshape(len(obs), -1)], 1)


def _models():
    from sklearn.ensemble import HistGradientBoostingClassifier, HistGradientBoostingRegressor

    return (lambda: HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, max_leaf_nodes=15,
                                                   l2_regularization=1.0),
            lambda: HistGradientBoostingRegressor(max_iter=200, learning_rate=0.05, max_leaf_nodes=15))


def r2(pred: np.ndarray, target: np.ndarray) -> float:
    pred, target = np.ravel(pred), np.ravel(target)
    return float(1 - ((pred - target) ** 2).sum() / ((target - target.mean()) ** 2).sum())


def cross_validate(data: dict[str, np.ndarray]) -> list[tuple[str, float, float, float]]:
    from sklearn.metrics import brier_score_loss, roc_auc_score
    from sklearn.model_selection import GroupKFold

    classifier, regressor = _models()
    x, h, eff = data["x"], data["h"], data["effects"]
    sets = {
        "observation (presence, x, y, vx, vy)": (5, []),
        "+ heading (cos_h, sin_h)": (7, []),
        "+ heading + destination (cos_d, sin_d)": (9, []),
        "observation + ego target speed": (5, [0, 1, 2]),
        "+ heading + destination + simulator state": (9, list(range(h.shape[1]))),
    }
    rows = []
    for name, (n_cols, hidden_cols) in sets.items():
        obs = x[:, :, :n_cols]
        X = np.concatenate([features(obs[:, :, :5]), obs[:, :, 5:].reshape(len(obs), -1), h[:, hidden_cols]], 1)
        aucs, skills, r2s = [], [], []
        for a in range(eff.shape[1]):
            y = eff[:, a, 1] > 0.5
            p, r = np.zeros(len(y)), np.zeros(len(y))
            for train, test in GroupKFold(n_splits=5).split(X, y, data["episode"]):
                p[test] = classifier().fit(X[train], y[train]).predict_proba(X[test])[:, 1]
                r[test] = regressor().fit(X[train], eff[train, a, 0]).predict(X[test])
            aucs.append(roc_auc_score(y, p))
            skills.append(1 - brier_score_loss(y, p) / brier_score_loss(y, np.full(len(y), y.mean())))
            r2s.append(r2(r, eff[:, a, 0]))
        rows.append((name, float(np.mean(aucs)), float(np.mean(skills)), float(np.mean(r2s))))
    return rows


def against_truth(data: dict[str, np.ndarray], truth_path: str, grounder_path: str | None) -> None:
    import torch

    from gapl.evaluation.advice import decision_metrics, load_truth, psi_values
    from gapl.grounder.train import load_grounder, predict

    classifier, regressor = _models()
    truth = load_truth(truth_path)
    tobs, teff = truth["observation"], truth["effects"]
    X, TX = features(data["x"][:, :, :5]), features(tobs)
    eff = data["effects"]

    def tree_effects(n: int) -> np.ndarray:
        out = np.zeros_like(teff, dtype=np.float64)
        for a in range(teff.shape[1]):
            out[:, a, 1] = classifier().fit(X[:n], eff[:n, a, 1] > 0.5).predict_proba(TX)[:, 1]
            for e in (0, 2, 3):
                out[:, a, e] = regressor().fit(X[:n], eff[:n, a, e]).predict(TX)
        return out

    sources = {"tree model, observation": tree_effects(len(X))}
    mean = std = None
    if grounder_path:
        model, _ = load_grounder(grounder_path)
        sources["grounder"] = predict(model, torch.as_tensor(tobs)).numpy()
        mean, std = (model.target_mean.double().numpy(), model.target_std.double().numpy())
    if mean is None:
        from gapl.evaluation.advice import truth_stats

        mean, std = truth_stats(teff)
    true_psi = psi_values(teff, mean, std)
    print(f"\ntruth set {truth_path}: {len(teff)} states, K = {truth.config.get('num_rollouts')}")
    print("| source | crash R² | reward R² | agreement | regret |\n|---|---|---|---|---|")
    for name, pred in sources.items():
        m = decision_metrics(psi_values(pred, mean, std), true_psi)
        print(f"| {name} | {r2(pred[:, :, 1], teff[:, :, 1]):.3f} | {r2(pred[:, :, 0], teff[:, :, 0]):.3f} | "
              f"{100 * m['agreement']:.1f} % | {m['regret']:.3f} |")
    print("\ntree model's crash R² on the truth set by warm-up states used:")
    for share in (0.25, 0.5, 1.0):
        n = int(round(share * len(X)))
        pred = np.zeros((len(TX), teff.shape[1]))
        for a in range(teff.shape[1]):
            pred[:, a] = classifier().fit(X[:n], eff[:n, a, 1] > 0.5).predict_proba(TX)[:, 1]
        print(f"  {n} states: {r2(pred, teff[:, :, 1]):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", required=True, help="a behaviour=random warm-up set (recipes/warmup.py out)")
    ap.add_argument("--truth", default=None, help="a truth set of the same scenario (recipes/advice_report.py)")
    ap.add_argument("--grounder", default=None, help="a grounder.pt to score beside the tree model")
    ap.add_argument("--out", default="/tmp/probe_grounder_information", help="where replay.npz is cached")
    args = ap.parse_args()
    try:
        import sklearn  # noqa: F401
    except ImportError:
        raise SystemExit("this probe needs scikit-learn: pip install -e '.[probe]'") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "replay.npz"
    if cache.exists():
        with np.load(cache) as z:
            data = {k: z[k] for k in z.files}
    else:
        data = replay(Path(args.warmup))
        tmp = out / "replay.tmp.npz"
        np.savez(tmp, **data)
        os.replace(tmp, cache)
    print(f"warm-up {args.warmup}: {len(data['x'])} states, {len(np.unique(data['episode']))} episodes replayed\n")
    print("5-fold cross-validation by episode on the warm-up's K = 1 targets:\n")
    print("| features | crash AUC | crash Brier skill | reward R² |\n|---|---|---|---|")
    for name, auc, skill, rr in cross_validate(data):
        print(f"| {name} | {auc:.3f} | {skill:.3f} | {rr:.3f} |")
    if args.truth:
        against_truth(data, args.truth, args.grounder)


if __name__ == "__main__":
    main()
