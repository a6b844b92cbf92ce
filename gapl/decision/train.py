"""The main job: ``python recipes/gapl_ppo.py scenario=merge`` (config: :class:`gapl.decision.config.TrainRunConfig`).

:func:`run` validates the config, locks the run directory and runs the stages, each reusing an
existing artifact whose config matches: 1. warm-up data (:func:`stage_warmup`), 2. grounder
(:func:`stage_grounder`), 3. joint training (:func:`train`: clipped PPO, TorchRL ``ClipPPOLoss`` + ``GAE``,
on the shaped reward with the distiller loss in the same optimizer step,
L = lambda_PPO L_PPO + lambda_Dis L_Dis; the loop in one function as in TorchRL's
``sota-implementations/ppo/ppo_mujoco.py``, with :func:`update`, :func:`log_batch` and
:func:`save_checkpoint`), 4. the evaluation summary (:func:`stage_eval`).
Checkpoints every ``checkpoint_every`` batches; ``resume=true`` continues after a kill
(:func:`load_resume_state`). With ``eval.every_frames=N`` training also evaluates the deterministic
policy every N frames (:func:`curve_point`) and keeps the rows in the checkpoint and ``<out>/curve.csv``.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

from gapl.decision.config import LEGACY_GROUNDER_MIRROR, TrainRunConfig


def as_config(cfg: dict | TrainRunConfig) -> TrainRunConfig:
    """The checked :class:`~gapl.decision.config.TrainRunConfig` of a plain nested dict (as Hydra composes
    ``recipes/config/gapl_ppo.yaml``; missing keys: the defaults) or of a typed config."""
    return TrainRunConfig.from_dict(cfg)


def stage_warmup(cfg: dict | TrainRunConfig):
    """The warm-up data ``(data, meta)`` of ``warmup:`` (generated unless a matching dataset exists)."""
    from gapl.effects.warmup import generate_warmup, load_warmup

    cfg = as_config(cfg)
    wcfg = cfg.warmup.config(cfg.scenario, cfg.env)
    generate_warmup(wcfg, progress=cfg.progress)
    return load_warmup(wcfg.out)


def stage_grounder(cfg: dict | TrainRunConfig, data, meta) -> Path:
    """The grounder checkpoint of ``grounder:`` trained on the warm-up data (reused when its data and config match)."""
    from gapl.envs import FEATURES
    from gapl.grounder.model import GrounderConfig
    from gapl.grounder.train import (
        GrounderFileError,
        dataset_frame,
        dataset_lanes,
        effect_metrics,
        load_grounder,
        plot_training_curves,
        predict,
        save_grounder,
        split_by_episode,
        train_grounder,
    )
    from gapl.locks import DirLock

    cfg = as_config(cfg)
    out = Path(cfg.grounder.out)
    ckpt = out / "grounder.pt"
    tcfg = cfg.grounder.config()
    mirror = cfg.grounder.use_mirror(cfg.scenario, cfg.env)

    def reusable(warn: bool) -> bool:  # a readable grounder.pt of this data and config (a damaged one is retrained)
        if not ckpt.exists():
            return False
        try:
            model, old = load_grounder(ckpt, scenario=cfg.scenario, n_vehicles=cfg.env.vehicles_count)
        except GrounderFileError as err:
            if warn:
                import logging

                logging.getLogger("gapl.gapl_ppo").warning("%s -- retraining it from the warm-up data", err)
            return False
        return old.get("data_identity") == meta["identity"] and old.get("data_states") == meta["states"] \
            and old.get("train_config") == json.loads(json.dumps(tcfg.__dict__)) and model.cfg.mirror == mirror \
            and model.cfg.approach == cfg.grounder.approach

    if reusable(warn=True):  # a finished grounder is read without the lock
        return ckpt
    with DirLock(out, what="grounder directory (grounder.out=)"):
        if reusable(warn=False):  # another run finished it just before we took the lock
            return ckpt
        data = data.to_tensordict()
        obs, eff = data["observation"], data["effects"]
        tr, va = split_by_episode(data["episode"], tcfg.val_fraction, tcfg.seed)
        mcfg = GrounderConfig(n_vehicles=obs.shape[1], n_features=obs.shape[2], mirror=mirror,
                              lanes=dataset_lanes(meta, "grounder.mirror") if mirror else 0,
                              approach=cfg.grounder.approach,
                              frame=dataset_frame(meta, "grounder.approach") if cfg.grounder.approach else ())
        model, hist = train_grounder(obs[tr], eff[tr], obs[va], eff[va], mcfg, tcfg, progress=cfg.progress,
                                     checkpoint=out / "train_state.pt", resume=cfg.resume)
        metrics = effect_metrics(predict(model, obs[va]).numpy(), eff[va].numpy())
        save_grounder(ckpt, model, {"scenario": cfg.scenario, "features": list(FEATURES),
                                    "data_identity": meta["identity"], "data_states": meta["states"],
                                    "train_config": tcfg.__dict__, "val_metrics": metrics})
        plot_training_curves(hist, out / "curves.png", f"grounder on {cfg.scenario}")
    return ckpt


def _summary_of(batch, key):
    done = batch["next", "done"].squeeze(-1)
    if key not in batch["next"].keys(True) or not done.any():
        return None
    return batch["next", key].squeeze(-1)[done].float()


RESUME_STATE_KEYS = ("loss", "distiller", "reward_norm", "optim", "torch_rng", "batch", "frames", "config")
"""What a ``checkpoint.pt`` must hold for ``resume=true`` (besides ``actor`` and ``history``, read when present)."""


def load_resume_state(cfg: TrainRunConfig, out: Path) -> dict | None:
    """The training state ``resume=true`` continues from (``None``: train from scratch), checked
    before any work: a damaged ``checkpoint.pt``/``history.json`` or a checkpoint of another config
    (:func:`gapl.runs.config_differences`) is a ``ConfigError`` naming the file and what to do.

    The returned state always has ``history`` (rows of batches 1..``batch``): the checkpoint's own,
    or, for a checkpoint written without it, ``history.json`` cut to the checkpoint's batches."""
    import logging

    from gapl.config import ConfigError
    from gapl.decision.pipeline import LEGACY_ADVICE_CREDIT
    from gapl.runs import RESUME_FIX, RunCheckpoint, config_differences, read_history

    state_path = out / "checkpoint.pt"
    if not cfg.resume:
        return None
    if not state_path.exists():
        logging.getLogger("gapl.gapl_ppo").warning(
            "resume=true: nothing to resume, %s does not exist; training from scratch", state_path)
        return None
    stored = RunCheckpoint.load(state_path, fix=RESUME_FIX)
    missing = stored.missing(RESUME_STATE_KEYS)
    if missing:
        raise ConfigError(f"{state_path} is not a complete recipes/gapl_ppo.py checkpoint (missing {missing}): "
                          f"{RESUME_FIX}")
    state = stored.state
    raw = dict(stored.raw_config)
    raw["decision"] = {"advice_credit": LEGACY_ADVICE_CREDIT, **(raw.get("decision") or {})}
    # written before grounder.mirror: its grounder was not mirrored, which is what the current value means where
    # it turns the mirror off (auto on merge), so only a change to a mirrored grounder is a difference
    unmirrored = cfg.grounder.mirror if not cfg.grounder.use_mirror(cfg.scenario, cfg.env) else LEGACY_GROUNDER_MIRROR
    raw["grounder"] = {"mirror": unmirrored, "approach": False, **(raw.get("grounder") or {})}
    diffs = config_differences(raw, cfg.to_dict())
    if diffs:
        raise ConfigError(f"resume=true: {state_path} was written with another config (checkpoint -> now: "
                          f"{'; '.join(diffs)}); resume with the checkpoint's values, choose another out=, or run "
                          "with resume=false to train from scratch")
    if "history" not in state:  # a checkpoint written without its history: history.json, cut to its batches
        hist_path = out / "history.json"
        rows = read_history(hist_path, fix=f"delete it to resume with no history rows before batch "
                                            f"{state['batch']}, or restore it") if hist_path.exists() else []
        state["history"] = [r for r in rows if isinstance(r.get("batch"), int) and r["batch"] <= state["batch"]]
    return state


def train(cfg: TrainRunConfig, grounder_ckpt: Path | None, stats, out: Path, *, resume_state: dict | None = None,
          budget=None, logger=None, stage_times: dict | None = None):
    """Joint PPO + distiller training of ``cfg`` in the run directory ``out``; returns ``(actor, distiller,
    reward_norm, history, LLM counters)``.

    Args:
        cfg: the run's config (a plain dict is read by :func:`as_config`).
        grounder_ckpt: the grounder checkpoint (presets with a grounder), or ``None``.
        stats: ``(mean, std)`` of the warm-up effects (the fixed ``Nor`` of the utilities).
        out: the run directory: ``checkpoint.pt`` every ``checkpoint_every`` batches, ``history.json``,
            ``curve.csv`` (``eval.every_frames`` > 0), ``logs/``.
        resume_state: :func:`load_resume_state`'s state to continue from, or ``None``.
        budget: the run's :class:`gapl.llm.evaluator.LLMBudget` (``None``: no caps).
        logger: a :class:`gapl.loggers.RunLogger` (``None``: one of ``cfg.logger`` in ``out``).
        stage_times: gets ``train_s``.
    """
    import torch
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from tqdm.auto import tqdm

    from gapl.decision.pipeline import TrainingCollection
    from gapl.decision.policy import make_actor_critic
    from gapl.decision.utility import Distiller, RunningNorm
    from gapl.experiments.curves import curve_csv_bytes, curve_due
    from gapl.llm.evaluator import LLMBudgetExceeded, LLMEffectEvaluator
    from gapl.transforms import LLM_CANDIDATES_KEY

    cfg = as_config(cfg)
    p, preset = cfg.ppo, cfg.preset_spec
    state_path = out / "checkpoint.pt"

    # Create the distiller, Nor(r_env) and the LLM evaluator (the env stages' trained / running parts)
    torch.manual_seed(cfg.seed)
    distiller, reward_norm = Distiller(*stats), RunningNorm()
    evaluator = LLMEffectEvaluator(cfg.llm, budget=budget) if preset.uses_llm else None

    # Create the collection (collector.kind); a resumed run goes on with new episodes (env seed offset
    # by the batches done), not a replay of the first ones
    done_batches = resume_state["batch"] if resume_state else 0
    collection = TrainingCollection(cfg, grounder_ckpt, distiller, reward_norm, evaluator, collector=cfg.collector,
                                    seed=cfg.seed + 1_000_003 * done_batches)
    try:
        # Create models: the same initial policy for every preset of a seed (fair ablations)
        torch.manual_seed(cfg.seed)
        n_obs = collection.env.observation_spec["observation"].shape[-2:]
        mask_key = LLM_CANDIDATES_KEY if (cfg.decision.mask_actions and preset.uses_llm) else None
        actor, critic = make_actor_critic(collection.env.action_spec, p.seq_len, n_obs[0], n_obs[1],
                                          d_model=p.d_model, mask_key=mask_key)
        with torch.no_grad():
            probe = collection.probe()
            actor(probe)
            critic(probe)

        # Create loss and optimizer: L = lambda_PPO L_PPO + lambda_Dis L_Dis in one Adam step
        loss_mod = ClipPPOLoss(actor, critic, clip_epsilon=p.clip, entropy_coeff=p.entropy,
                               normalize_advantage=True, loss_critic_type="smooth_l1")
        # deactivate_vmap: the critic on the batch and on its next states as two calls instead of under vmap,
        # which has no batching rule for CPU attention (the same values, about a third less time)
        gae = GAE(gamma=p.gamma, lmbda=p.lmbda, value_network=critic, average_gae=False, deactivate_vmap=True)
        optim = torch.optim.Adam([{"params": loss_mod.parameters(), "lr": p.lr},
                                  {"params": distiller.parameters(), "lr": p.distiller_lr}])

        # Restore a resumed run; the files on disk then match its checkpoint
        batch_idx, frames_done, history, curve = 0, 0, [], []
        if resume_state is not None:
            restore_training_state(resume_state, state_path, loss_mod, actor, distiller, reward_norm, optim)
            batch_idx, frames_done = resume_state["batch"], resume_state["frames"]
            history, curve = list(resume_state["history"]), list(resume_state.get("curve", []))
        start_batch = batch_idx
        sync_run_files(out, history, frames_done)
        curves = bool(cfg.eval.every_frames)  # learning-curve points; the initial policy is point 0
        if curves:
            if frames_done == 0:
                curve = [curve_point(cfg, grounder_ckpt, actor, distiller, reward_norm, 0, 0, budget=budget)]
            _write(out / "curve.csv", curve_csv_bytes(curve))
        if logger is None:
            from gapl.loggers import RunLogger

            logger = RunLogger(cfg.logger, out)  # logs/ (CSV) + the chosen one (docs/logging.md)

        # What collection changes besides the batch, as it was after the last finished batch
        # (a checkpoint saves this, so a budget stop mid-batch resumes from the batch before)
        def collection_state() -> dict:
            import copy

            return {"reward_norm": copy.deepcopy(reward_norm.state_dict()), "torch_rng": torch.get_rng_state()}

        def checkpoint() -> None:
            save_checkpoint(out, loss_mod=loss_mod, actor=actor, distiller=distiller, optim=optim,
                            collected=collected, batch=batch_idx, frames=frames_done, cfg=cfg, history=history,
                            evaluator=evaluator, curve=curve)

        # Main loop
        t0 = time.time()
        remaining = p.total_frames - frames_done
        if remaining > 0:
            collector = collection.collector(actor, p.frames_per_batch, remaining)
            bar = tqdm(total=p.total_frames, initial=frames_done, unit="frame", desc=f"{cfg.preset} {cfg.scenario}",
                       disable=not cfg.progress, dynamic_ncols=True)
            collected = collection_state()
            try:
                for batch in collector:
                    batch = collection.postprocess(batch)  # multi_sync: reward stages, LLM counters
                    batch_idx += 1
                    frames_done += batch.numel()

                    # Compute GAE (decision.advice_credit), then the PPO (+ distiller) epochs over shuffled minibatches
                    advantages(batch, gae, cfg.decision.advice_credit if preset.shapes_reward else "return")
                    flat = batch.reshape(-1)
                    losses_ppo, losses_dis, entropies = [], [], []
                    for _ in range(p.epochs):
                        perm = torch.randperm(flat.shape[0])
                        for i in range(0, flat.shape[0], p.minibatch):
                            l_ppo, l_dis, ent = update(flat[perm[i : i + p.minibatch]], loss_mod, distiller, optim, p,
                                                       train_distiller=preset.trains_distiller)
                            losses_ppo.append(l_ppo)
                            entropies.append(ent)
                            if l_dis is not None:
                                losses_dis.append(l_dis)

                    # Log the batch
                    row = log_batch(batch, batch_idx, frames_done, losses_ppo, losses_dis, logger, evaluator,
                                    entropies=entropies,
                                    frames_per_s=frames_done / max(time.time() - t0, 1e-9) if start_batch == 0
                                    else None)
                    history.append(row)
                    bar.update(batch.numel())
                    bar.set_postfix(ret_env=row["episode_return_env"], ret_shaped=row["episode_return_shaped"])
                    collected = collection_state()

                    # Learning-curve point (own env, training's RNG untouched) and checkpoint
                    point = curves and curve_due(frames_done, cfg.eval.every_frames)
                    if point:
                        curve.append(curve_point(cfg, grounder_ckpt, actor, distiller, reward_norm, batch_idx,
                                                 frames_done, budget=budget))
                    if batch_idx % cfg.checkpoint_every == 0 or frames_done >= p.total_frames or point:
                        checkpoint()  # every curve row is in a checkpoint before it is in curve.csv
                    if point:
                        _write(out / "curve.csv", curve_csv_bytes(curve))
            except LLMBudgetExceeded as err:
                bar.close()
                collection.close()
                checkpoint()  # the state after the last finished batch; the batch in collection is dropped
                raise LLMBudgetExceeded(err.field, err.limit, err.calls, err.cost_usd, detail=(
                    f"Training stopped during batch {batch_idx + 1}; {state_path} holds batch {batch_idx} "
                    f"({frames_done} frames): raise {err.field} and rerun with resume=true to continue (or add "
                    "llm.on_budget=fallback to go on with the grounder-only utility)")) from None
            bar.close()
        collection.close()
    except BaseException:
        collection.close()
        raise
    if stage_times is not None:
        stage_times["train_s"] = round(time.time() - t0, 1)
    counters = evaluator.counters.as_dict() if evaluator else None
    if evaluator:
        evaluator.close()
    return actor, distiller, reward_norm, history, counters


def advantages(batch, gae, credit: str = "return") -> None:
    """Write ``advantage`` and ``value_target`` into ``batch`` (in place, no grad).

    ``credit="return"``: GAE on ``("next", "reward")``, the shaped reward (the paper). ``credit="step"``: GAE on the
    shaped reward minus the advice's share (``("next", "gapl", "advice_reward")``, so the critic learns the value
    of the env-reward part only), then each step's advice share is added to that step's advantage: the advice
    rates the action taken in its state and is not discounted into the return of the steps before it.
    ``("next", "reward")`` is left as collected."""
    import torch

    from gapl.decision.utility import ADVICE_CREDITS
    from gapl.transforms import ADVICE_REWARD_KEY

    if credit not in ADVICE_CREDITS:
        raise ValueError(f"credit={credit!r}; allowed: {ADVICE_CREDITS}")
    with torch.no_grad():
        if credit == "return":
            gae(batch)
            return
        reward, advice = batch["next", "reward"], batch["next", *ADVICE_REWARD_KEY]
        batch["next", "reward"] = reward - advice
        try:
            gae(batch)
        finally:
            batch["next", "reward"] = reward
        batch["advantage"] = batch["advantage"] + advice


def update(minibatch, loss_mod, distiller, optim, p, *, train_distiller: bool) -> tuple[float, float | None, float]:
    """One optimizer step on ``minibatch``: ``lambda_PPO (L_objective + L_critic + L_entropy)``, plus
    ``lambda_Dis L_Dis`` over the LLM's valid candidates when ``train_distiller``; gradients clipped to
    ``p.max_grad_norm`` over the actor-critic and the distiller. Returns ``(L_PPO, L_Dis or None, H)``,
    ``H`` the policy's mean entropy on the minibatch [nats] before the step (``ClipPPOLoss``'s ``entropy``)."""
    import torch

    from gapl.decision.utility import distiller_loss
    from gapl.transforms import GRO_EFFECTS_KEY, LLM_CANDIDATES_KEY, LLM_EFFECTS_KEY, LLM_VALID_KEY

    terms = loss_mod(minibatch)
    l_ppo = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
    total, l_dis = p.lambda_ppo * l_ppo, None
    if train_distiller:
        mask = minibatch[LLM_CANDIDATES_KEY] & minibatch[LLM_VALID_KEY].unsqueeze(-1)
        l_dis = distiller_loss(distiller, minibatch[LLM_EFFECTS_KEY], minibatch[GRO_EFFECTS_KEY], mask)
        total = total + p.lambda_dis * l_dis
    optim.zero_grad()
    total.backward()
    torch.nn.utils.clip_grad_norm_(list(loss_mod.parameters()) + list(distiller.parameters()), p.max_grad_norm)
    optim.step()
    return float(l_ppo.detach()), None if l_dis is None else float(l_dis.detach()), float(terms["entropy"].detach())


def log_batch(batch, batch_idx: int, frames: int, losses_ppo: list[float], losses_dis: list[float], logger,
              evaluator, *, frames_per_s: float | None, entropies: list[float] | None = None) -> dict:
    """The history row of one batch (losses, episode returns, crashes, the sampling policy's mean entropy
    ``policy_entropy`` [nats; ln 5 = 1.609 is uniform] and the share of each action in the collected frames
    ``action_share``, index order of ``gapl.actions``), logged with the LLM metrics
    (``gapl.loggers.PPO_METRICS``) at step ``frames``.

    A batch of grid envs (``env.grid``: the td has ``("next", "grid_cell")``) adds ``episode_cells``, the
    cell of each episode that ended in the batch (:func:`gapl.envs.grid.finished_episode_cells`), to the
    row, and ``grid_episodes_cell<i>`` (episodes of cell ``i`` in the batch) to the logged metrics."""
    shaped = _summary_of(batch, "episode_reward")
    raw = _summary_of(batch, ("gapl", "episode_env_reward"))
    crashed = batch["next", "crashed"][batch["next", "done"].squeeze(-1)]
    row = {"batch": batch_idx, "frames": frames, "loss_ppo": sum(losses_ppo) / len(losses_ppo),
           "loss_distiller": sum(losses_dis) / len(losses_dis) if losses_dis else None,
           "episode_return_shaped": shaped.mean().item() if shaped is not None else None,
           "episode_return_env": (raw if raw is not None else shaped).mean().item() if shaped is not None else None,
           "episodes": int(batch["next", "done"].sum()), "crashes": int(crashed.sum()),
           "policy_entropy": sum(entropies) / len(entropies) if entropies else None,
           "action_share": _action_share(batch["action"]),
           "frames_per_s": frames_per_s}
    cell_counts = {}
    if ("next", "grid_cell") in batch.keys(True):
        from gapl.envs.grid import finished_episode_cells

        row["episode_cells"] = finished_episode_cells(batch)
        for cell in row["episode_cells"]:
            name = f"grid_episodes_cell{cell['grid_cell']}"
            cell_counts[name] = cell_counts.get(name, 0) + 1
    logger.log({**row, **cell_counts, **_batch_metrics(row, evaluator)}, step=frames)
    return row


def _action_share(action) -> list[float]:
    """The share of each of the 5 meta-actions (``gapl.actions`` index order) among a batch's actions."""
    import torch

    from gapl.actions import N_ACTIONS

    counts = torch.bincount(action.reshape(-1).long(), minlength=N_ACTIONS).double()
    return [round(float(c), 4) for c in counts / counts.sum().clamp_min(1.0)]


def save_checkpoint(out: Path, *, loss_mod, actor, distiller, optim, collected: dict, batch: int, frames: int,
                    cfg: TrainRunConfig, history: list[dict], evaluator, curve: list[dict]) -> None:
    """Write ``<out>/checkpoint.pt`` (the training state, the config, the history and curve rows, the
    LLM budget spent) and then ``<out>/history.json``, each atomically (:func:`_write`).
    ``collected``: ``reward_norm`` and ``torch_rng`` as they were after the last finished batch."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"loss": loss_mod.state_dict(), "actor": actor.state_dict(), "distiller": distiller.state_dict(),
                "reward_norm": collected["reward_norm"], "optim": optim.state_dict(),
                "torch_rng": collected["torch_rng"], "batch": batch, "frames": frames, "config": cfg.to_dict(),
                "history": history, "llm_budget": evaluator.budget.state() if evaluator else None, "curve": curve},
               buf)
    _write(out / "checkpoint.pt", buf.getvalue())  # the history inside: a kill before the next line loses no row
    _write(out / "history.json", json.dumps(history, indent=1).encode())


def restore_training_state(state: dict, path: Path, loss_mod, actor, distiller, reward_norm, optim) -> None:
    """Load a resume state into the models, the optimizer and torch's RNG; a state that does not fit
    is a :class:`gapl.runs.DamagedFileError` naming ``path``."""
    import torch

    try:
        loss_mod.load_state_dict(state["loss"])
        if "actor" in state:
            actor.load_state_dict(state["actor"])
        distiller.load_state_dict(state["distiller"])
        reward_norm.load_state_dict(state["reward_norm"])
        optim.load_state_dict(state["optim"])
        torch.set_rng_state(state["torch_rng"])
    except (RuntimeError, KeyError, ValueError, TypeError) as err:
        from gapl.runs import RESUME_FIX, DamagedFileError, error_reason

        raise DamagedFileError(f"{path} does not fit this run's model ({error_reason(err)}): {RESUME_FIX}") from None


def sync_run_files(out: Path, history: list[dict], frames: int) -> None:
    """``history.json`` rewritten from the checkpoint's rows and CSV log rows past ``frames`` dropped
    (:func:`gapl.runs.truncate_csv_logs`): the files on disk match the checkpoint training goes on from."""
    from gapl.runs import truncate_csv_logs

    _write(out / "history.json", json.dumps(history, indent=1).encode())
    if (out / "logs").is_dir():
        truncate_csv_logs(out / "logs", frames)


@contextlib.contextmanager
def _writing(path: Path):
    """Around a ``gapl.io`` atomic write of ``path``: a failed write (full disk, read-only filesystem,
    no permission) becomes a ``ConfigError`` naming the file; the previous version stays as it was."""
    from gapl.config import ConfigError

    try:
        yield
    except OSError as err:
        raise ConfigError(f"cannot write {path} ({_os_reason(err)}): {_STORAGE_FIX}") from err


def _write(path: Path, data: bytes) -> None:
    """``gapl.io.atomic_write_bytes`` under :func:`_writing`."""
    from gapl.io import atomic_write_bytes

    with _writing(path):
        atomic_write_bytes(path, data)


_STORAGE_FIX = ("free disk space or make the directory writable, or choose another out=; the files written before "
                "(checkpoint.pt, history.json) are intact, so resume=true continues from the last checkpoint")


def _os_reason(err: OSError) -> str:
    import errno as _errno
    import os

    name = _errno.errorcode.get(err.errno, "") if err.errno else ""
    text = err.strerror or (os.strerror(err.errno) if err.errno else str(err))
    return f"{name}: {text}" if name else text


def _batch_metrics(row: dict, evaluator) -> dict:
    """The logged metrics of one batch beyond its history row (names: ``gapl.loggers.PPO_METRICS``)."""
    from gapl.actions import ACTION_NAMES

    out = {"collision_rate": row["crashes"] / row["episodes"] if row["episodes"] else None,
           **{f"action_share_{name}": share for name, share in zip(ACTION_NAMES, row["action_share"], strict=True)}}
    if evaluator is not None:
        c = evaluator.counters.as_dict()  # cumulative over this process's training
        out.update({"llm_calls_per_step": c["calls_per_step"], "llm_tokens_per_step": c["tokens_per_step"],
                    "llm_cost_usd": evaluator.budget.state()["cost_usd"], "llm_cost_usd_per_step": c["cost_usd_per_step"],
                    "llm_latency_s_per_step": c["latency_s_per_step"], "llm_fallbacks": c["fallbacks"],
                    "llm_budget_fallbacks": c["budget_fallbacks"]})
    return out


def _driving(episodes: list[dict]) -> dict:
    """:func:`gapl.evaluation.metrics.driving_summary` of :func:`stage_eval`'s episodes."""
    from gapl.evaluation.metrics import driving_summary

    return driving_summary(episodes)


EVAL_SEED_BASE = 10_000
"""The final evaluation plays ``recipes/evaluate.py seeds=[EVAL_SEED_BASE + seed]``'s episodes."""


def eval_episode_pairs(cfg: TrainRunConfig) -> list[tuple[int, int]]:
    """``(seed, episode)`` pairs of the final evaluation (:func:`gapl.evaluation.evaluate.episode_seeds`):
    episode ``i`` is ``recipes/evaluate.py seeds=[10_000 + seed]``'s episode ``i``, the same for the
    policy and for ``eval.baseline``. Training never resets an env with these seeds (its envs are seeded
    once per collector start, see ``docs/learning_curves.md``)."""
    return [(EVAL_SEED_BASE + cfg.seed, i) for i in range(cfg.eval.episodes)]


def stage_eval(cfg: TrainRunConfig, ckpt, actor, distiller, reward_norm, budget=None):
    """The final evaluation: ``eval.episodes`` deterministic episodes, each reset with its own env seed
    (:func:`eval_episode_pairs`)."""
    if cfg.eval.episodes == 0:
        return [], None
    from gapl.evaluation.evaluate import episode_seeds

    env_seeds = [episode_seeds(s, i)[0] for s, i in eval_episode_pairs(cfg)]
    return evaluate_policy(cfg, ckpt, actor, distiller, reward_norm, env_seeds=env_seeds, budget=budget)


def stage_baseline(cfg: TrainRunConfig) -> list[dict]:
    """``eval.baseline`` (IDM/MOBIL by default) on the final evaluation's episodes: the same env reset seeds
    (:func:`eval_episode_pairs`), the same scenario knobs and grid; episode records as dicts
    (:class:`gapl.evaluation.metrics.EpisodeRecord`). Empty for ``none`` or ``eval.episodes=0``."""
    if cfg.eval.baseline == "none" or cfg.eval.episodes == 0:
        return []
    from gapl.envs import make_gym_env
    from gapl.evaluation.evaluate import evaluate_planner
    from gapl.evaluation.planners import make_planner

    knobs = dict(cfg.env.knobs)
    planner = make_planner(cfg.eval.baseline, scenario=cfg.scenario, vehicles_count=cfg.env.vehicles_count,
                           env_knobs=knobs)
    env = make_gym_env(cfg.scenario, vehicles_count=cfg.env.vehicles_count, grid=cfg.env.grid, **knobs)
    try:
        records = evaluate_planner(planner, cfg.scenario, eval_episode_pairs(cfg), env=env)
    finally:
        env.close()
    return [r.to_json() for r in records]


def baseline_summary(cfg: TrainRunConfig, records: list[dict]) -> dict | None:
    """The summary's ``baseline`` block: the planner, its success and collision rates, env return and
    :func:`gapl.evaluation.metrics.driving_summary` on the final evaluation's episodes (None without one)."""
    if not records:
        return None
    n, driving = len(records), _driving(records)
    return {"planner": cfg.eval.baseline, "episodes": n, "env_seeds": [r["env_seed"] for r in records],
            "success_rate": driving["success_rate"],
            "collision_rate": sum(bool(r["crashed"]) for r in records) / n,
            "return_env": sum(float(r["env_return"]) for r in records) / n,
            "driving": driving}


def curve_point(cfg: TrainRunConfig, ckpt, actor, distiller, reward_norm, batch: int, frames: int, budget=None) -> dict:
    """One learning-curve row (:func:`gapl.experiments.curves.curve_row`): the current deterministic policy on the
    ``eval.curve_episodes`` fixed episodes (env seeds :func:`gapl.experiments.curves.curve_env_seeds`, disjoint from
    training's), by the final evaluation's code. Training's random streams (torch, numpy, ``random``)
    are restored afterwards, so a run trains the same policy with or without curve points."""
    import random

    import numpy as np
    import torch

    from gapl.experiments.curves import curve_env_seeds, curve_row

    np_state, py_state = np.random.get_state(), random.getstate()
    try:
        with torch.random.fork_rng(devices=[]):
            episodes, _ = evaluate_policy(cfg, ckpt, actor, distiller, reward_norm, budget=budget,
                                          env_seeds=curve_env_seeds(cfg.eval.curve_episodes))
    finally:
        np.random.set_state(np_state)
        random.setstate(py_state)
    return curve_row(batch, frames, episodes)


def evaluate_policy(cfg: TrainRunConfig, ckpt, actor, distiller, reward_norm, *, episodes: int | None = None,
                    seed: int | None = None, env_seeds: list[int] | None = None, budget=None):
    """``(episode records, LLM counters)`` of the deterministic ``actor`` on a fresh one-env stack of the
    run's preset (``Nor(r_env)`` frozen): ``episodes`` episodes of an env seeded once with ``seed``, or
    one episode per ``env_seeds`` entry, each reset with ``reset(seed=...)``."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from gapl.decision.pipeline import make_gapl_env_from_config
    from gapl.evaluation.metrics import driving_metrics, goal_reached, route_reference
    from gapl.llm.evaluator import LLMEffectEvaluator

    evaluator = LLMEffectEvaluator(cfg.llm, budget=budget) if cfg.preset_spec.uses_llm else None
    env = make_gapl_env_from_config(cfg, ckpt, distiller, reward_norm, evaluator, num_envs=1, seed=seed,
                                    update_reward_norm=False)
    env.eval()
    resets = [{"seed": s} for s in env_seeds] if env_seeds is not None else [{}] * episodes
    episodes = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for reset_kwargs in resets:
            td0 = env.reset(**reset_kwargs)
            reference = route_reference(env, cfg.scenario)  # the state right after this episode's reset
            td = env.rollout(10_000, actor, break_when_any_done=True, auto_reset=False, tensordict=td0)
            last = td[-1]["next"]
            crashed = bool(last["crashed"].item())
            trajectory = torch.cat([td0["ego_position"].reshape(1, 2), td["next", "ego_position"].reshape(-1, 2)])
            episodes.append({
                "env_seed": reset_kwargs.get("seed"), "start_position": trajectory[0].tolist(),
                "steps": int(td.shape[0]), "crashed": crashed,
                "return_shaped": float(last["episode_reward"].item()),
                "return_env": float(last["gapl", "episode_env_reward"].item()) if ("gapl", "episode_env_reward")
                in last.keys(True) else float(last["episode_reward"].item()),
                # success, progress, speed, actions (gapl.evaluation.metrics.driving_metrics; docs/metrics.md)
                **driving_metrics(cfg.scenario, reference, trajectory.double().numpy(),
                                  td["action"].reshape(-1).tolist(), crashed=crashed,
                                  truncated=bool(last["truncated"].item()),
                                  arrived=goal_reached(env, cfg.scenario, reference)),
            })
    env.close()
    counters = evaluator.counters.as_dict() if evaluator else None
    if evaluator:
        evaluator.close()
    return episodes, counters


def validate(cfg: dict | TrainRunConfig) -> TrainRunConfig:
    """The checked config (:meth:`TrainRunConfig.from_dict`: every field by its declaration, then the
    rules about combinations), and the logger's optional package, before any work.

    Each error names the field and the allowed values (``gapl.config.ConfigError``)."""
    from gapl.loggers import check_logger

    cfg = as_config(cfg)
    check_logger(cfg.logger)  # a missing optional package stops here, before any work
    return cfg


STORAGE_ERRNOS = frozenset({"ENOSPC", "EDQUOT", "EROFS", "EACCES", "EPERM", "ENOTDIR", "EISDIR", "EEXIST", "EFBIG"})
"""``OSError``s of the run directory that :func:`run` reports as ``ConfigError`` (full disk, read-only,
no permission, a file in the way) instead of a traceback."""


def lock_run_dir(out: Path):
    """A held :class:`gapl.locks.DirLock` on the run directory ``out`` (created if missing).

    Raises ``ConfigError``: another process runs in ``out`` (``LockedError``, naming it), ``out`` is
    a file, or it cannot be created or written."""
    import errno as _errno

    from gapl.config import ConfigError
    from gapl.locks import DirLock

    if out.exists() and not out.is_dir():
        raise ConfigError(f"out={str(out)!r} is a file, not a directory; choose a directory for the run")
    try:
        return DirLock(out, what="run directory (out=)").acquire()
    except OSError as err:
        if _errno.errorcode.get(err.errno) not in STORAGE_ERRNOS:
            raise
        raise ConfigError(f"out={str(out)!r} cannot be used as the run directory ({_os_reason(err)}"
                          f"{': ' + str(err.filename) if err.filename else ''}); choose a writable directory") from None


def run(cfg: dict | TrainRunConfig) -> dict:
    """The whole job in the run directory ``out``, locked for its duration (one run per ``out=``);
    returns the summary. ``cfg``: a :class:`TrainRunConfig` or the plain nested dict Hydra composes from
    ``recipes/config/gapl_ppo.yaml``. Every error a user can act on is a ``ConfigError``
    (``error: ...``, exit 2)."""
    import errno as _errno

    from gapl.config import ConfigError
    from gapl.io import remove_stale_temps

    cfg = validate(cfg)
    if cfg.preset_spec.uses_llm:  # the LLM cache and (hosted models) one request, before any work
        from gapl.llm.evaluator import check_provider

        check_provider(cfg.llm)
    if cfg.collector.backend == "ray" and cfg.collector.address is not None:  # the cluster answers, before any work
        from gapl.experiments.ray_cluster import ClusterConfig, probe

        probe(ClusterConfig(address=cfg.collector.address, connect_timeout_s=cfg.collector.connect_timeout_s),
              prefix="collector")
    out = Path(cfg.out)
    lock = lock_run_dir(out)
    try:
        for name in ("checkpoint.pt", "history.json", "summary.json"):
            remove_stale_temps(out / name)  # left by a kill during a write; no other writer while we hold the lock
        return _run_locked(cfg, out, load_resume_state(cfg, out))
    except OSError as err:
        if _errno.errorcode.get(err.errno) not in STORAGE_ERRNOS:
            raise
        where = f" {err.filename}" if err.filename else ""
        raise ConfigError(f"cannot write{where} ({_os_reason(err)}): {_STORAGE_FIX}") from err
    finally:
        lock.release()


def _run_locked(cfg: TrainRunConfig, out: Path, resume_state: dict | None) -> dict:
    import torch

    from gapl.io import atomic_write_json

    times = {}
    t = time.time()
    data, meta = stage_warmup(cfg)
    times["warmup_s"] = round(time.time() - t, 1)
    flat = torch.as_tensor(data["effects"].numpy()).reshape(-1, 4)
    stats = (flat.mean(0), flat.std(0).clamp_min(1e-6))
    t = time.time()
    ckpt = stage_grounder(cfg, data, meta) if cfg.preset_spec.uses_grounder else None
    times["grounder_s"] = round(time.time() - t, 1)
    from gapl.llm.evaluator import LLMBudget
    from gapl.loggers import RunLogger

    spent = (resume_state or {}).get("llm_budget") or {}  # a resumed run counts what the runs before it spent
    llm_cfg, uses_llm = cfg.llm, cfg.preset_spec.uses_llm
    budget = LLMBudget.from_config(llm_cfg, spent_calls=spent.get("calls", 0), spent_cost_usd=spent.get("cost_usd", 0.0))
    logger = RunLogger(cfg.logger, out)  # logs/ (CSV) + the chosen one (docs/logging.md)
    try:
        actor, distiller, reward_norm, history, train_llm = train(cfg, ckpt, stats, out, resume_state=resume_state,
                                                                  budget=budget, logger=logger, stage_times=times)
        t = time.time()
        episodes, eval_llm = stage_eval(cfg, ckpt, actor, distiller, reward_norm, budget=budget)
        baseline_records = stage_baseline(cfg)
        n = len(episodes)
        if n:
            logger.log({"eval_success_rate": _driving(episodes)["success_rate"],
                        "eval_collision_rate": sum(e["crashed"] for e in episodes) / n,
                        "eval_return_env": sum(e["return_env"] for e in episodes) / n,
                        "eval_return_shaped": sum(e["return_shaped"] for e in episodes) / n},
                       step=history[-1]["frames"] if history else 0)
        videos = []
        if cfg.eval.video:  # MP4 + GIF of the saved policy, effects panel (gapl.video)
            from gapl.video import record_policy_videos

            videos = record_policy_videos(out / "checkpoint.pt", out / "videos",
                                          episodes=cfg.eval.video_episodes,
                                          llm_config=llm_cfg if uses_llm else None,
                                          budget=budget)
        times["eval_s"] = round(time.time() - t, 1)
    finally:
        logger.close()
    summary = {
        "scenario": cfg.scenario, "preset": cfg.preset, "seed": cfg.seed,
        "llm_backend": llm_cfg.backend if uses_llm else None,
        "frames": history[-1]["frames"] if history else 0,
        "eval_episodes": n,
        "collision_rate": sum(e["crashed"] for e in episodes) / n if n else None,
        # success rate, progress, speed, action histogram (gapl.evaluation.metrics.driving_summary; docs/metrics.md)
        "success_rate": _driving(episodes)["success_rate"] if n else None,
        "eval_driving": _driving(episodes) if n else None,
        "eval_return_env": sum(e["return_env"] for e in episodes) / n if n else None,
        "eval_return_shaped": sum(e["return_shaped"] for e in episodes) / n if n else None,
        # eval.baseline (IDM/MOBIL) on the same episodes: the same env reset seeds
        "baseline": baseline_summary(cfg, baseline_records),
        "llm_calls_per_step_train": train_llm["calls_per_step"] if train_llm else 0.0,
        "llm_cache_hit_rate_train": train_llm["cache_hit_rate"] if train_llm else None,
        "llm_fallbacks_train": train_llm["fallbacks"] if train_llm else None,
        # tokens, cost and call latency per step (cost: litellm's accounting, 0 for the offline backends)
        "llm_tokens_per_step_train": train_llm["tokens_per_step"] if train_llm else 0.0,
        "llm_cost_usd_train": train_llm["cost_usd"] if train_llm else 0.0,
        "llm_latency_s_per_step_train": train_llm["latency_s_per_step"] if train_llm else 0.0,
        "llm_budget": {"max_calls": llm_cfg.max_calls, "max_cost_usd": llm_cfg.max_cost_usd,
                       "on_budget": llm_cfg.on_budget, **budget.state()},
        "videos": videos,
        "stage_seconds": times,
        "last_batch": history[-1] if history else None,
    }
    with _writing(out / "summary.json"):
        atomic_write_json(out / "summary.json", {**summary, "episodes": episodes, "llm_train": train_llm,
                                                 "llm_eval": eval_llm, "baseline_episodes": baseline_records})
    return summary


def format_comparison(summary: dict) -> str:
    """The policy and ``eval.baseline`` side by side on the final evaluation's episodes (one line each):
    success, collision rate, progress, mean speed, env return and the action histogram. Empty without an evaluation."""
    if not summary.get("eval_episodes"):
        return ""
    rows = [(f"policy ({summary['preset']})", summary["success_rate"], summary["collision_rate"],
             summary["eval_driving"], summary["eval_return_env"])]
    b = summary.get("baseline")
    if b:
        rows.append((b["planner"], b["success_rate"], b["collision_rate"], b["driving"], b["return_env"]))
    width = max(len(r[0]) for r in rows)
    lines = [f"{summary['scenario']}, {summary['eval_episodes']} evaluation episodes (the same env seeds for each row):"]
    for name, success, cr, driving, ret in rows:
        success_text = "n/a" if success is None else f"{100 * success:5.1f} %"
        speed, progress = driving["mean_speed"]["mean"], driving["progress"]["mean"]
        speed_text = "n/a" if speed is None else f"{speed:5.2f} m/s"
        progress_text = "n/a" if progress is None else f"{progress:6.1f} m"
        lines.append(f"  {name:<{width}}  success {success_text}  CR {100 * cr:5.1f} %  "
                     f"progress {progress_text}  speed {speed_text}  env return {ret:6.2f}  "
                     f"actions {driving['actions_text']}")
    return "\n".join(lines)
