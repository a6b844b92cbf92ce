"""LLMEffectEvaluator: one structured prompt per decision step, through litellm only.

``evaluate(online_data_list)`` renders the Appendix B prompt for each state, answers repeated
prompts from the persistent cache, sends the misses **concurrently** (a batch of 4 envs waits for
one round trip, not four), asks for ``n_samples`` answers per prompt (the paper averages 3
queries; sent as ``n`` choices of one call where the provider supports ``n``, else as separate
calls), validates them strictly (:mod:`gapl.llm.parsing`) and averages the valid ones.

Failures: transport errors (timeouts, 429 with Retry-After, 5xx, refused connections) are retried
up to ``num_retries`` times with exponential backoff; an answer that does not validate is asked
again up to ``parse_retries`` times; after that the state gets a **marked fallback**: zeros with
``valid = False`` and a counter, never a silent zero (training then uses the grounder-only utility
for that state, see ``DistillerTransform``). A provider that keeps failing stops the run: once
``failure_window`` states have been evaluated, a share of fallbacks among the last
``failure_window`` above ``max_failure_ratio`` raises :class:`LLMFailureRatioError`. API keys
come from the environment (litellm reads ``OPENAI_API_KEY`` etc. itself); gapl never takes, logs,
caches or checkpoints them.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import logging
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

import gapl.llm  # noqa: F401  (sets LITELLM_LOCAL_MODEL_COST_MAP before litellm is imported)
from gapl.actions import N_ACTIONS
from gapl.config import ConfigError, check_choice, check_float, check_int
from gapl.llm.cache import ResponseCache, cache_key
from gapl.llm.parsing import ParseError, parse_effects
from gapl.llm.prompt import build_prompt

log = logging.getLogger("gapl.llm")

DEFAULT_MODEL = "gapl-rules/v1"
OFFLINE_PROVIDERS = {
    "gapl-rules": "rule-based effect estimator (not a language model)",
    "local": "local LLM in-process via llama-cpp-python",
}


@dataclass(frozen=True)
class LLMConfig:
    """LLM stage settings (``llm:`` in the recipes' configs).

    Attributes:
        model: any litellm model string; default ``gapl-rules/v1``, the offline rule-based backend.
        temperature: sampling temperature (paper: 0.7).
        max_tokens: answer budget.
        timeout: seconds per request.
        num_retries: transport retries per request (backoff ``backoff * 2^k``, Retry-After honoured).
        parse_retries: extra requests after an answer that fails validation.
        n_samples: answers averaged per state (paper: 3).
        response_format: ``auto`` (JSON object mode where litellm says the provider supports it),
            ``json_object`` or ``none``.
        api_base: base URL of an OpenAI-compatible server (``openai/<name>`` models), or None.
        cache_path: sqlite response cache, or None for no cache.
        quantize: state abstraction of the prompt: ``False`` (exact), ``bins`` (= ``True``) or ``sectors``
            (``gapl.llm.prompt``; more cache hits, coarser estimates).
        concurrency: simultaneous requests for one batch of states.
        backoff: first retry delay [s].
        max_failure_ratio: largest tolerated share of fallbacks (states whose answers all failed or
            were invalid) among the last ``failure_window`` evaluated states; above it
            :meth:`LLMEffectEvaluator.evaluate` raises :class:`LLMFailureRatioError`. 1.0 disables
            the check. Default 0.5: a provider that fails every second state is down, not flaky.
        failure_window: number of most recent evaluated states (cache hits count as successes) the
            ratio is taken over; the check starts once that many states have been evaluated.
    """

    model: str = DEFAULT_MODEL
    temperature: float = 0.7
    max_tokens: int = 1024
    timeout: float = 30.0
    num_retries: int = 3
    parse_retries: int = 1
    n_samples: int = 3
    response_format: str = "auto"
    api_base: str | None = None
    cache_path: str | None = "artifacts/llm_cache.sqlite"
    quantize: bool | str = False
    concurrency: int = 4
    backoff: float = 0.5
    max_failure_ratio: float = 0.5
    failure_window: int = 50
    extra: dict[str, Any] = field(default_factory=dict)

    def __new__(cls, *args, **kwargs):
        # an unknown key (e.g. from the recipes' ``llm:`` section) names the allowed keys instead of
        # a bare "unexpected keyword argument"
        allowed = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(allowed))
        if unknown:
            raise ConfigError(f"llm: unknown key(s) {unknown}; allowed keys: {sorted(allowed)}")
        return super().__new__(cls)

    def __post_init__(self):
        if not isinstance(self.model, str) or "/" not in self.model:
            raise ConfigError(f"model={self.model!r} must be a litellm model string 'provider/name' "
                              f"(e.g. {DEFAULT_MODEL!r}, 'openai/gpt-4.1-nano', 'ollama/llama3')")
        check_float("temperature", self.temperature, min_value=0.0, max_value=2.0)
        check_int("max_tokens", self.max_tokens, min_value=16)
        check_float("timeout", self.timeout, min_value=0.0, max_value=3600.0, min_inclusive=False)
        check_int("num_retries", self.num_retries, min_value=0, max_value=20)
        check_int("parse_retries", self.parse_retries, min_value=0, max_value=20)
        check_int("n_samples", self.n_samples, min_value=1, max_value=16)
        check_choice("response_format", self.response_format, ("auto", "json_object", "none"))
        check_int("concurrency", self.concurrency, min_value=1, max_value=64)
        check_float("backoff", self.backoff, min_value=0.0, max_value=60.0)
        from gapl.llm.prompt import QUANTIZE_CHOICES

        check_choice("quantize", self.quantize, QUANTIZE_CHOICES)
        check_float("max_failure_ratio", self.max_failure_ratio, min_value=0.0, max_value=1.0)
        check_int("failure_window", self.failure_window, min_value=1, max_value=100_000)
        if not isinstance(self.extra, dict):
            raise ConfigError(f"extra={self.extra!r} must be a mapping of extra litellm.completion arguments")
        for secret in ("api_key", "key", "token"):
            if secret in self.extra:
                raise ConfigError(f"extra.{secret}: API keys are read from the environment, never from config")
        if self.api_base is not None:
            from urllib.parse import parse_qs, urlsplit

            if not isinstance(self.api_base, str) or not self.api_base.startswith(("http://", "https://")):
                raise ConfigError(f"api_base={self.api_base!r} must be an http(s) URL or null")
            url = urlsplit(self.api_base)
            if url.username or url.password or any(k.lower() in ("key", "api_key", "token", "access_token")
                                                   for k in parse_qs(url.query)):
                # the config is copied into checkpoints and summaries: it must never carry a credential
                raise ConfigError("api_base must not carry credentials (user:password@ or a key/token query "
                                  "parameter); API keys are read from the environment, never from config")

    @property
    def provider(self) -> str:
        return self.model.split("/", 1)[0]

    @property
    def backend(self) -> str:
        """What produced the numbers, for every summary and table."""
        if self.provider in OFFLINE_PROVIDERS:
            return f"{self.model} ({OFFLINE_PROVIDERS[self.provider]})"
        return self.model


class LLMFailureRatioError(ConfigError):
    """Too many LLM evaluations fell back (``max_failure_ratio`` exceeded); the message gives the
    observed ratio, the limit and the counters. A :class:`ConfigError` because the usual cause is a
    wrong ``llm.model`` / ``llm.api_base`` / key, and so that the recipes report it as ``error: ...``."""


@dataclass
class LLMCounters:
    steps: int = 0  # states evaluated (decision steps x envs)
    calls: int = 0  # litellm.completion invocations, retries included
    cache_hits: int = 0
    cache_misses: int = 0
    transport_errors: int = 0
    parse_failures: int = 0  # answers (choices) that failed validation
    fallbacks: int = 0  # states that got the marked fallback
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0  # summed wall time of calls
    cost_usd: float = 0.0  # where litellm knows the price

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["calls_per_step"] = self.calls / self.steps if self.steps else 0.0
        d["cache_hit_rate"] = self.cache_hits / (self.cache_hits + self.cache_misses) if self.cache_hits + self.cache_misses else 0.0
        d["mean_call_latency_s"] = self.latency_s / self.calls if self.calls else 0.0
        return d


_RETRYABLE_NAMES = ("RateLimitError", "Timeout", "APIConnectionError", "InternalServerError", "ServiceUnavailableError",
                    "APIError", "BadGatewayError")


def _retry_after(err: Exception) -> float | None:
    resp = getattr(err, "response", None)
    headers = getattr(resp, "headers", None) or {}
    value = headers.get("retry-after") or headers.get("Retry-After") if hasattr(headers, "get") else None
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


class LLMEffectEvaluator:
    def __init__(self, config: LLMConfig = LLMConfig()):
        import litellm

        from gapl.llm.backends import register_backends

        register_backends()
        if config.provider == "local":
            from gapl.llm.local import register_local

            register_local()
        litellm.suppress_debug_info = True  # no "Provider List" banners on stdout
        self.config = config
        self.litellm = litellm
        self.counters = LLMCounters()
        self._lock = threading.Lock()
        self.cache = ResponseCache(config.cache_path) if config.cache_path else None
        self.json_object = self._use_json_object()
        self.use_n = self._supports_n()
        self._pool = cf.ThreadPoolExecutor(config.concurrency, thread_name_prefix="gapl-llm")
        self._recent: collections.deque[bool] = collections.deque(maxlen=config.failure_window)  # True = fallback

    # ----------------------------------------------------------- provider capabilities
    def _supported_params(self) -> list[str] | None:
        if self.config.provider in OFFLINE_PROVIDERS:
            return ["n", "temperature", "max_tokens", "response_format"]
        try:
            return self.litellm.get_supported_openai_params(model=self.config.model.split("/", 1)[1],
                                                            custom_llm_provider=self.config.provider)
        except Exception:  # unknown provider/model: be conservative
            return None

    def _use_json_object(self) -> bool:
        if self.config.response_format == "none":
            return False
        if self.config.response_format == "json_object":
            return True
        params = self._supported_params() or []
        return "response_format" in params

    def _supports_n(self) -> bool:
        return "n" in (self._supported_params() or [])

    # ----------------------------------------------------------- one request
    def _request(self, messages: list[dict], n: int) -> tuple[list[str], dict]:
        """One litellm call with bounded retries; returns (choice texts, usage)."""
        cfg = self.config
        kwargs: dict[str, Any] = dict(model=cfg.model, messages=messages, temperature=cfg.temperature,
                                      max_tokens=cfg.max_tokens, timeout=cfg.timeout, num_retries=0, **cfg.extra)
        if n > 1:
            kwargs["n"] = n
        if self.json_object:
            kwargs["response_format"] = {"type": "json_object"}
        if cfg.api_base:
            kwargs["api_base"] = cfg.api_base
        attempt = 0
        while True:
            t0 = time.perf_counter()
            with self._lock:
                self.counters.calls += 1
            try:
                resp = self.litellm.completion(**kwargs)
            except Exception as err:  # noqa: BLE001 - classified below
                with self._lock:
                    self.counters.latency_s += time.perf_counter() - t0
                    self.counters.transport_errors += 1
                retryable = type(err).__name__ in _RETRYABLE_NAMES or isinstance(err, (TimeoutError, ConnectionError))
                if not retryable or attempt >= cfg.num_retries:
                    raise
                delay = cfg.backoff * (2**attempt)
                ra = _retry_after(err)
                if ra is not None:
                    delay = max(delay, min(ra, 30.0))
                log.warning("LLM call failed (%s), retry %d/%d in %.1fs", type(err).__name__, attempt + 1,
                            cfg.num_retries, delay)
                time.sleep(delay)
                attempt += 1
                continue
            texts = [(c.message.content or "") for c in resp.choices]
            usage = getattr(resp, "usage", None)
            cost = 0.0
            if cfg.provider not in OFFLINE_PROVIDERS:
                try:
                    cost = float(self.litellm.completion_cost(completion_response=resp) or 0.0)
                except Exception:  # noqa: BLE001 - price unknown
                    cost = 0.0
            with self._lock:
                self.counters.latency_s += time.perf_counter() - t0
                self.counters.prompt_tokens += int(getattr(usage, "prompt_tokens", 0) or 0)
                self.counters.completion_tokens += int(getattr(usage, "completion_tokens", 0) or 0)
                self.counters.cost_usd += cost
            return texts, {"prompt_tokens": getattr(usage, "prompt_tokens", 0)}

    def _sample(self, messages: list[dict]) -> list[str]:
        n = self.config.n_samples
        if self.use_n or n == 1:
            return self._request(messages, n)[0]
        texts: list[str] = []
        for _ in range(n):
            texts += self._request(messages, 1)[0]
        return texts

    # ----------------------------------------------------------- one state
    def evaluate_prompt(self, prompt: str) -> tuple[np.ndarray, bool]:
        """Effects ``[5, 4]`` (gapl signs) and validity for one prompt."""
        cfg = self.config
        messages = [{"role": "user", "content": prompt}]
        params = {"temperature": cfg.temperature, "max_tokens": cfg.max_tokens, "n": cfg.n_samples,
                  "json_object": self.json_object, "api_base": cfg.api_base}
        key = cache_key(cfg.model, messages, params)
        cached = self.cache.get(key) if self.cache is not None else None
        if cached is not None:
            with self._lock:
                self.counters.cache_hits += 1
            effects = [parse_effects(t)[0] for t in cached["texts"]]
            return np.mean(effects, axis=0), True
        with self._lock:
            self.counters.cache_misses += 1
        for _ in range(cfg.parse_retries + 1):
            try:
                texts = self._sample(messages)
            except Exception as err:  # noqa: BLE001 - retries exhausted
                log.warning("LLM request failed after retries: %s", type(err).__name__)
                break
            good, valid_texts = [], []
            for t in texts:
                try:
                    good.append(parse_effects(t)[0])
                    valid_texts.append(t)
                except ParseError as err:
                    with self._lock:
                        self.counters.parse_failures += 1
                    log.info("invalid LLM answer: %s", err)
            if good:
                if self.cache is not None:
                    self.cache.put(key, cfg.model, {"texts": valid_texts})
                return np.mean(good, axis=0), True
        with self._lock:
            self.counters.fallbacks += 1
            n_fallbacks = self.counters.fallbacks
        # every fallback is logged; as a warning on a 1-2-5 schedule (1, 2, 5, 10, 20, ...) so a long
        # run with a flaky provider does not flood the log
        digits = str(n_fallbacks)
        level = logging.WARNING if digits[0] in "125" and set(digits[1:]) <= {"0"} else logging.INFO
        log.log(level, "LLM fallback #%d: no valid answer for this state (transport errors so far: %d, invalid "
                "answers so far: %d); it gets llm_valid=False and the grounder-only utility", n_fallbacks,
                self.counters.transport_errors, self.counters.parse_failures)
        return np.zeros((N_ACTIONS, 4)), False

    def evaluate(self, online_data: list[dict], horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Effects ``[B, 5, 4]`` and validity ``[B]`` for a batch of online-data dicts."""
        prompts = [build_prompt(d, horizon, json_object=self.json_object) for d in online_data]
        with self._lock:
            self.counters.steps += len(prompts)
        unique = list(dict.fromkeys(prompts))  # identical states in one batch: one request
        results = dict(zip(unique, self._pool.map(self.evaluate_prompt, unique)))
        effects = np.stack([results[p][0] for p in prompts]).astype(np.float32)
        valid = np.array([results[p][1] for p in prompts], dtype=bool)
        self._recent.extend(not results[p][1] for p in unique)
        self._check_failure_ratio()
        return effects, valid

    def _check_failure_ratio(self) -> None:
        cfg = self.config
        if cfg.max_failure_ratio >= 1.0 or len(self._recent) < cfg.failure_window:
            return
        failed = sum(self._recent)
        ratio = failed / len(self._recent)
        if ratio > cfg.max_failure_ratio:
            c = self.counters
            raise LLMFailureRatioError(
                f"llm.max_failure_ratio: {failed} of the last {len(self._recent)} LLM evaluations fell back "
                f"(ratio {ratio:.2f} > max_failure_ratio={cfg.max_failure_ratio:g}; allowed values: numbers in "
                f"[0, 1], 1 disables the check; window llm.failure_window={cfg.failure_window}). Totals: "
                f"{c.fallbacks} fallbacks, {c.transport_errors} transport errors, {c.parse_failures} invalid "
                f"answers, {c.calls} calls, model={cfg.model!r}. Check that the provider (llm.model, llm.api_base, "
                "the key in the environment) is reachable and the model answers in the requested format.")

    def close(self) -> None:
        self._pool.shutdown(wait=False)
        if self.cache is not None:
            self.cache.close()
