"""Generate the grounder's warm-up dataset: ``python recipes/warmup.py scenario=merge samples=2000``.

A uniform random policy visits states; each state gets o^SIM for all 5 actions from stochastic
simulator rollouts (see ``gapl/effects/warmup.py``). Runs on ``workers`` processes, shows a tqdm bar with
samples/s and ETA, checkpoints every finished episode, and resumes after a kill: rerun the same
command. A damaged dataset (``meta.json`` or a file under ``data/``, found by its checksum) is
rebuilt from the chunks, a damaged chunk is generated again; Ctrl-C (exit 130) and SIGTERM (exit
143) stop the worker processes too. Errors print as ``error: ...`` with exit code 2. The command line over
:func:`gapl.effects.warmup.run` (fields: :class:`gapl.effects.warmup.WarmupConfig`).
"""

from __future__ import annotations

import os
import sys
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

from gapl.effects.warmup import run  # also registers the config schema (warmup_schema)

warnings.filterwarnings("ignore", category=DeprecationWarning)


@hydra.main(version_base=None, config_path="config", config_name="warmup")
def main(cfg: DictConfig) -> None:
    from gapl.cli import exit_after_interrupt
    from gapl.config import ConfigError

    try:
        out, meta = run(OmegaConf.to_container(cfg, resolve=True))
    except (ConfigError, TypeError) as err:  # a bad value; a damaged dataset that could not be rebuilt; a lock
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        exit_after_interrupt(130, "warm-up: interrupted; the finished episodes are kept, rerun the same command to "
                                  "resume")
    except SystemExit as stop:  # SIGTERM while the pool runs (gapl.effects.warmup._exit_on_sigterm)
        if stop.code != 143:
            raise
        exit_after_interrupt(143)  # its handler printed the message
    print(
        f"warm-up {meta['config']['scenario']}: {meta['states']} states x 5 actions = {meta['samples']} samples, "
        f"{meta['episodes']} episodes, {meta['seconds_this_run']} s this run -> {os.path.abspath(out)}"
    )


if __name__ == "__main__":
    main()
