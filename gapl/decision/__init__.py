"""Effect-Aware Decision Maker and Joint Training (paper: "Effect-Aware Decision Maker", "Joint Training").

* :mod:`gapl.decision.utility`     psi, the distiller D_theta and its loss, Nor(r_env)
* :mod:`gapl.decision.transforms`  :class:`~gapl.decision.transforms.DistillerTransform` (u_llm, u_gro),
  :class:`~gapl.decision.transforms.ShapedRewardTransform` (w_env r_env + w_llm u_llm + w_gro u_gro)
* :mod:`gapl.decision.policy`      the PPO actor-critic over the observation
* :mod:`gapl.decision.pipeline`    presets (:class:`~gapl.decision.pipeline.Preset`: gapl, wo_llm, wo_sim,
  wo_distiller), the transformed env, training collection
* :mod:`gapl.decision.config`      the main job's typed config (:class:`~gapl.decision.config.TrainRunConfig`)
* :mod:`gapl.decision.train`       the main job: stages, the PPO + distiller training loop, evaluation summary
"""
