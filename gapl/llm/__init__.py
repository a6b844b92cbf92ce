"""LLM Effect Evaluator (paper: "LLM-based Effect Evaluator", Appendix B).

* :mod:`gapl.llm.prompt`    state -> online data (compact JSON + summary) -> the Appendix B prompt
* :mod:`gapl.llm.parsing`   strict validation of the JSON answer (pydantic)
* :mod:`gapl.llm.cache`     persistent sqlite response cache (WAL; safe across processes)
* :mod:`gapl.llm.backends`  offline backends behind litellm (``gapl-rules/v1``: rule-based estimator)
* :mod:`gapl.llm.evaluator` :class:`LLMEffectEvaluator`: litellm calls, retries, cache, counters

Every call goes through ``litellm.completion``, so any litellm model string works
(``openai/gpt-4.1-nano``, ``ollama/...``, ``hosted_vllm/...``, ``openai/<name>`` + ``api_base``).
"""

import os

# litellm fetches its model cost map from the network at import unless told otherwise, and a
# short-lived process can then abort at exit: always use the bundled copy.
os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
