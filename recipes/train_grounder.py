"""Train the grounder: ``python recipes/train_grounder.py scenario=intersection``.

Loads a warm-up dataset, splits it by episode, trains with Adam + early stopping, and writes to
``out``: ``grounder.pt`` (checkpoint with config, normalisation and data provenance),
``metrics.json`` (held-out MAE / R^2 / AUROC / Brier per head), ``curves.png`` (train and
validation loss of the four effect dimensions) and TorchRL CSV logs.

The whole training state is written atomically to ``out/train_state.pt`` after every epoch; after
a kill, rerun with ``resume=true`` to continue from the last finished epoch (the result is the
same model an uninterrupted run gives). A ``train_state.pt`` that cannot be read (truncated,
overwritten) is reported and the training starts over; ``grounder.pt`` is always written anew from
the training result, so a damaged one is replaced. The config is validated before any data is
read, the warm-up data is checked against its checksums (``gapl.effects.warmup.load_warmup``), and ``out``
is locked while the run writes there (a second run on it stops with an error naming the holder).
The command line over :func:`gapl.grounder.train.run` (config: recipes/config/grounder.yaml).
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig

from gapl.cli import USER_ERRORS, quiet_warnings, run_command
from gapl.grounder.train import run

quiet_warnings()


@hydra.main(version_base=None, config_path="config", config_name="grounder")
def main(cfg: DictConfig) -> None:
    values, prov = run_command(cfg, run, errors=(*USER_ERRORS, ValueError))
    m = prov["val_metrics"]
    print(json.dumps({k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in m.items()}))
    print(f"saved {Path(values['out']) / 'grounder.pt'} ({prov['epochs_run']} epochs, {prov['train_states']} train states)")


if __name__ == "__main__":
    main()
