"""LLMEffectEvaluator: one structured prompt per decision step, through litellm only.

``evaluate(online_data_list)`` renders the Appendix B prompt for each state, answers repeated
prompts from the persistent cache, sends the misses **concurrently** (a batch of 4 envs waits for
one round trip, not four), asks for ``n_samples`` answers per prompt (the paper averages 3
queries; sent as ``n`` choices of one call where the provider supports ``n``, else as separate
calls), validates them strictly (:mod:`gapl.llm.parsing`) and averages the valid ones.
For an in-process backend that answers batched requests (``gapl-rules``:
:func:`gapl.llm.backends.answers_batches`) the misses of one batch go to litellm as **one** call
carrying all their prompts, instead of one call per state: the answers, the cache rows and every
counter are the ones of one call per state (``calls`` counts each prompt of a batched call, as the
budget does), only litellm's per-call overhead is paid once per batch.

Failures: transport errors (timeouts, 429 with Retry-After, 5xx, refused connections) are retried
up to ``num_retries`` times with exponential backoff; ``timeout`` bounds each request as a whole
(a wall-clock deadline from sending it to the answer's last byte: a server that drips its answer
byte by byte is cut off there, and the request counts as a timeout); an answer that does not validate is asked
again up to ``parse_retries`` times; after that the state gets a **marked fallback**: zeros with
``valid = False`` and a counter, never a silent zero (training then uses the grounder-only utility
for that state, see ``DistillerTransform``). A provider that keeps failing stops the run: once
``failure_window`` states have been evaluated, a share of fallbacks among the last
``failure_window`` above ``max_failure_ratio`` raises :class:`LLMFailureRatioError`. API keys
come from the environment (litellm reads ``OPENAI_API_KEY`` etc. itself); gapl never takes, logs,
caches or checkpoints them.

Budgets (:class:`LLMBudget`): ``max_calls`` caps the litellm calls (retries included) and
``max_cost_usd`` the spent cost (litellm's ``completion_cost``; 0 for the offline backends and for
models litellm has no price for). Both are checked before each call: the call that would exceed
``max_calls``, or any call once the spent cost is at or above ``max_cost_usd``, is not sent (calls
already in flight finish, so the cost may pass the cap by at most ``concurrency - 1`` calls). Then
``on_budget=stop`` raises :class:`LLMBudgetExceeded` (naming the cap) and ``on_budget=fallback``
gives the state the marked fallback (counted in ``budget_fallbacks``, not in the failure ratio);
cache hits are still answered either way.

:func:`check_provider` sends one request before any long work (the recipes call it before the
warm-up), so that an unknown provider, model, key or ``api_base`` stops a run at once, with
litellm's own message.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures as cf
import logging
import os
import re
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

import gapl.llm  # noqa: F401  (sets LITELLM_LOCAL_MODEL_COST_MAP before litellm is imported)
from gapl.actions import N_ACTIONS
from gapl.config import ConfigError, check_choice, check_float, check_int
from gapl.llm.backends import BATCH_PROMPTS_PARAM, RULE_MODELS, answers_batches
from gapl.llm.cache import ResponseCache, cache_key
from gapl.llm.parsing import DEFAULT_MAX_ANSWER_CHARS, parse_effects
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
        model: any litellm model string; default ``gapl-rules/v1``, the offline rule-based backend
            (``gapl-rules/v2``: its rules with the rollouts' repeat-the-action semantics, ``docs/llm.md``).
        temperature: sampling temperature (paper: 0.7).
        max_tokens: answer budget.
        timeout: seconds one request may take as a whole (a wall-clock deadline from sending it to the
            answer's last byte, so a server that drips bytes cannot stretch it; then it is a timeout,
            retried like other transport errors).
        num_retries: transport retries per request (backoff ``backoff * 2^k``, Retry-After honoured).
        parse_retries: extra requests after an answer that fails validation.
        n_samples: answers averaged per state (paper: 3).
        max_answer_chars: longest answer read; a longer one is invalid (a parse failure), unread.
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
        max_calls: most litellm calls (retries included) of the whole run, or None for no cap
            (:class:`LLMBudget`; a resumed ``recipes/gapl_ppo.py`` run counts the calls recorded in its
            checkpoint).
        max_cost_usd: most spent cost [USD] by litellm's cost accounting, or None for no cap (the
            offline backends cost 0).
        on_budget: what a reached cap does: ``stop`` (raise :class:`LLMBudgetExceeded`; the recipes
            stop with a checkpoint) or ``fallback`` (the marked fallback for every state that would
            need a call: training goes on with the grounder-only utility, counted in
            ``budget_fallbacks``).
    """

    model: str = DEFAULT_MODEL
    temperature: float = 0.7
    max_tokens: int = 1024
    timeout: float = 30.0
    num_retries: int = 3
    parse_retries: int = 1
    n_samples: int = 3
    max_answer_chars: int = DEFAULT_MAX_ANSWER_CHARS
    response_format: str = "auto"
    api_base: str | None = None
    cache_path: str | None = "artifacts/llm_cache.sqlite"
    quantize: bool | str = False
    concurrency: int = 4
    backoff: float = 0.5
    max_failure_ratio: float = 0.5
    failure_window: int = 50
    max_calls: int | None = None
    max_cost_usd: float | None = None
    on_budget: str = "stop"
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
        if self.provider == "gapl-rules":
            if self.model.split("/", 1)[1] not in RULE_MODELS:
                raise ConfigError(f"model={self.model!r}: the rule-based backend has the models "
                                  f"{[f'gapl-rules/{n}' for n in sorted(RULE_MODELS)]}")
        check_float("temperature", self.temperature, min_value=0.0, max_value=2.0)
        check_int("max_tokens", self.max_tokens, min_value=16)
        check_float("timeout", self.timeout, min_value=0.0, max_value=3600.0, min_inclusive=False)
        check_int("num_retries", self.num_retries, min_value=0, max_value=20)
        check_int("parse_retries", self.parse_retries, min_value=0, max_value=20)
        check_int("n_samples", self.n_samples, min_value=1, max_value=16)
        check_int("max_answer_chars", self.max_answer_chars, min_value=100, max_value=100_000_000)
        check_choice("response_format", self.response_format, ("auto", "json_object", "none"))
        check_int("concurrency", self.concurrency, min_value=1, max_value=64)
        check_float("backoff", self.backoff, min_value=0.0, max_value=60.0)
        from gapl.llm.prompt import QUANTIZE_CHOICES

        check_choice("quantize", self.quantize, QUANTIZE_CHOICES)
        check_float("max_failure_ratio", self.max_failure_ratio, min_value=0.0, max_value=1.0)
        check_int("failure_window", self.failure_window, min_value=1, max_value=100_000)
        if self.max_calls is not None:
            check_int("max_calls", self.max_calls, min_value=0)
        if self.max_cost_usd is not None:
            check_float("max_cost_usd", self.max_cost_usd, min_value=0.0)
        check_choice("on_budget", self.on_budget, ON_BUDGET)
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


ON_BUDGET = ("stop", "fallback")
"""Allowed values of ``llm.on_budget`` (:class:`LLMConfig`)."""


class LLMBudgetExceeded(ConfigError):
    """A budget cap (``llm.max_calls`` or ``llm.max_cost_usd``) is reached with ``llm.on_budget=stop``.

    Attributes:
        field: the cap's config key, ``llm.max_calls`` or ``llm.max_cost_usd``.
        limit: its value.
        calls: litellm calls spent when it was reached.
        cost_usd: cost spent then [USD].
    """

    def __init__(self, field: str, limit: float, calls: int, cost_usd: float, detail: str = ""):
        self.field, self.limit, self.calls, self.cost_usd = field, limit, calls, cost_usd
        super().__init__(f"{field}={limit:g} reached ({calls} LLM calls, ${cost_usd:.6f} spent); no further LLM "
                         "calls were sent. " + (detail or f"Raise {field} (or set llm.on_budget=fallback to go on "
                                                          "with the grounder-only utility)"))


class _BudgetReached(Exception):
    """Internal: :meth:`LLMBudget.reserve` refused a call (carries the :class:`LLMBudgetExceeded`)."""

    def __init__(self, error: LLMBudgetExceeded):
        super().__init__(str(error))
        self.error = error


class LLMBudget:
    """Calls and cost spent against ``max_calls`` / ``max_cost_usd`` (None: no cap), thread-safe;
    one instance may be shared by several evaluators of one run (training and evaluation).

    ``spent_calls`` / ``spent_cost_usd``: what earlier parts of the run already spent (a resumed run)."""

    def __init__(self, max_calls: int | None = None, max_cost_usd: float | None = None, *,
                 spent_calls: int = 0, spent_cost_usd: float = 0.0):
        self.max_calls, self.max_cost_usd = max_calls, max_cost_usd
        self.calls, self.cost_usd = int(spent_calls), float(spent_cost_usd)
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, config: LLMConfig, **spent: Any) -> LLMBudget:
        return cls(config.max_calls, config.max_cost_usd, **spent)

    def exceeded(self) -> LLMBudgetExceeded | None:
        """The cap that refuses the next call, or None."""
        with self._lock:
            return self._exceeded()

    def _exceeded(self) -> LLMBudgetExceeded | None:
        if self.max_calls is not None and self.calls >= self.max_calls:
            return LLMBudgetExceeded("llm.max_calls", self.max_calls, self.calls, self.cost_usd)
        if self.max_cost_usd is not None and self.cost_usd >= self.max_cost_usd:
            return LLMBudgetExceeded("llm.max_cost_usd", self.max_cost_usd, self.calls, self.cost_usd)
        return None

    def reserve(self) -> None:
        """Count one call about to be sent; raises :class:`_BudgetReached` instead when a cap refuses it."""
        with self._lock:
            err = self._exceeded()
            if err is not None:
                raise _BudgetReached(err)
            self.calls += 1

    def reserve_many(self, k: int) -> tuple[int, _BudgetReached | None]:
        """Count up to ``k`` calls about to be sent, in order, as :meth:`reserve` would one by one:
        ``(granted, None)`` when all ``k`` are granted, else ``(granted, refusal)`` with the
        :class:`_BudgetReached` of the first refused call."""
        with self._lock:
            for granted in range(k):
                err = self._exceeded()
                if err is not None:
                    return granted, _BudgetReached(err)
                self.calls += 1
            return k, None

    def add_cost(self, cost_usd: float) -> None:
        with self._lock:
            self.cost_usd += float(cost_usd)

    def state(self) -> dict[str, Any]:
        """``{"calls", "cost_usd"}`` spent (for checkpoints: ``spent_calls``/``spent_cost_usd`` on resume)."""
        with self._lock:
            return {"calls": self.calls, "cost_usd": self.cost_usd}


class LLMFailureRatioError(ConfigError):
    """Too many LLM evaluations fell back (``max_failure_ratio`` exceeded); the message gives the
    observed ratio, the limit and the counters. A :class:`ConfigError` because the usual cause is a
    wrong ``llm.model`` / ``llm.api_base`` / key, and so that the recipes report it as ``error: ...``."""


@dataclass
class LLMCounters:
    steps: int = 0  # states evaluated (decision steps x envs)
    calls: int = 0  # model requests (litellm.completion invocations; each prompt of a batched one), retries included
    cache_hits: int = 0
    cache_misses: int = 0
    cache_unreadable: int = 0  # cached rows that could not be read (damaged): counted as misses too
    transport_errors: int = 0
    parse_failures: int = 0  # answers (choices) that failed validation
    fallbacks: int = 0  # states that got the marked fallback
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0  # summed wall time of the litellm invocations (a batched one counted once)
    cost_usd: float = 0.0  # where litellm knows the price
    budget_fallbacks: int = 0  # states that got the marked fallback because a budget cap refused the call

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["calls_per_step"] = self.calls / self.steps if self.steps else 0.0
        d["tokens_per_step"] = (self.prompt_tokens + self.completion_tokens) / self.steps if self.steps else 0.0
        d["cost_usd_per_step"] = self.cost_usd / self.steps if self.steps else 0.0
        d["latency_s_per_step"] = self.latency_s / self.steps if self.steps else 0.0
        d["cache_hit_rate"] = self.cache_hits / (self.cache_hits + self.cache_misses) if self.cache_hits + self.cache_misses else 0.0
        d["mean_call_latency_s"] = self.latency_s / self.calls if self.calls else 0.0
        return d


_RETRYABLE_NAMES = ("RateLimitError", "Timeout", "APIConnectionError", "InternalServerError", "ServiceUnavailableError",
                    "APIError", "BadGatewayError")


def _is_retryable(err: BaseException) -> bool:
    return type(err).__name__ in _RETRYABLE_NAMES or isinstance(err, (TimeoutError, ConnectionError))


_SECRET_VALUE = re.compile(r"\b(sk|pk|rk|key|api)[-_][A-Za-z0-9_\-]{6,}")


def describe_error(err: BaseException, limit: int = 600) -> str:
    """``Type: message`` of a litellm error for logs and errors, one line, with anything that looks
    like a key masked (the values of ``*KEY*`` / ``*TOKEN*`` / ``*SECRET*`` environment variables and
    ``sk-...``-like strings)."""
    msg = " ".join(str(err).split())
    for name, value in os.environ.items():
        if len(value) >= 8 and any(w in name.upper() for w in ("KEY", "TOKEN", "SECRET", "PASSWORD")):
            msg = msg.replace(value, "***")
    msg = _SECRET_VALUE.sub(lambda m: m.group(1) + "-***", msg)
    if len(msg) > limit:
        msg = msg[: limit - 1] + "…"
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


class LLMRequestTimeout(TimeoutError):
    """A request did not finish within ``llm.timeout`` (wall clock, the whole request)."""


class _IOLoop:
    """One asyncio loop per process, in a daemon thread, that runs ``litellm.acompletion`` for every
    evaluator: ``asyncio.wait_for`` cancels a request at its deadline, which closes its connection
    (a thread blocked in a synchronous read could not be stopped)."""

    _lock = threading.Lock()
    _loop: asyncio.AbstractEventLoop | None = None
    _thread: threading.Thread | None = None
    _pid: int | None = None

    @classmethod
    def get(cls) -> asyncio.AbstractEventLoop:
        with cls._lock:
            if cls._loop is None or cls._pid != os.getpid() or not cls._thread.is_alive():
                loop = asyncio.new_event_loop()
                thread = threading.Thread(target=loop.run_forever, name="gapl-llm-io", daemon=True)
                thread.start()
                cls._loop, cls._thread, cls._pid = loop, thread, os.getpid()
            return cls._loop


def _in_process(litellm: Any, provider: str) -> bool:
    """Providers answered by Python code in this process (gapl's offline backends and any other
    ``litellm.custom_provider_map`` handler): called synchronously, no network, no deadline."""
    return provider in OFFLINE_PROVIDERS or any(p.get("provider") == provider for p in litellm.custom_provider_map)


def _completion(litellm: Any, kwargs: dict[str, Any], timeout: float) -> Any:
    """``litellm.completion(**kwargs)``, bounded by ``timeout`` seconds of wall clock for network
    providers (``litellm.acompletion`` under ``asyncio.wait_for`` on :class:`_IOLoop`).

    Raises :class:`LLMRequestTimeout` at the deadline; litellm's own errors otherwise."""
    if _in_process(litellm, kwargs["model"].split("/", 1)[0]):
        return litellm.completion(**kwargs)

    async def call():
        return await asyncio.wait_for(litellm.acompletion(**kwargs), timeout)

    fut = asyncio.run_coroutine_threadsafe(call(), _IOLoop.get())
    try:
        return fut.result(timeout + 30.0)  # the loop enforces the deadline; this only guards a stuck loop
    except TimeoutError:  # asyncio's and concurrent.futures' TimeoutError are this one since Python 3.11
        fut.cancel()
        raise LLMRequestTimeout(f"no complete answer within llm.timeout={timeout:g} s") from None


def _supported_params(litellm: Any, config: LLMConfig) -> list[str] | None:
    if config.provider in OFFLINE_PROVIDERS:
        return ["n", "temperature", "max_tokens", "response_format"]
    try:
        return litellm.get_supported_openai_params(model=config.model.split("/", 1)[1],
                                                   custom_llm_provider=config.provider)
    except Exception:  # unknown provider/model: be conservative
        return None


def _json_object_mode(litellm: Any, config: LLMConfig) -> bool:
    if config.response_format == "none":
        return False
    if config.response_format == "json_object":
        return True
    return "response_format" in (_supported_params(litellm, config) or [])


def check_provider(config: LLMConfig, *, cache: bool = True) -> bool:
    """Send one small request to ``config``'s provider, before any long work.

    With ``cache`` (default), ``llm.cache_path`` is opened once first, so that a path that cannot be
    a cache (:class:`gapl.llm.cache.ResponseCache`) stops the run here too. The offline backends
    (``gapl-rules/...``, ``local/...``) and other in-process litellm providers need no request
    (True at once). The request mirrors the evaluator's (model, ``api_base``,
    temperature, response format, ``extra``; a short answer) and is bounded by ``llm.timeout``.

    Returns:
        True when the provider answered; False after a transient failure (timeout, 429, 5xx,
        refused connection: logged as a warning; the run goes on, failed requests become marked
        fallbacks and ``llm.max_failure_ratio`` stops it if they persist).

    Raises:
        ConfigError: any other failure (unknown provider or model, missing or wrong key, a bad
            request), with litellm's own message (keys masked).
    """
    if cache and config.cache_path:
        ResponseCache(config.cache_path).close()
    if config.provider in OFFLINE_PROVIDERS:
        return True
    import litellm

    from gapl.llm.backends import register_backends

    register_backends()
    litellm.suppress_debug_info = True
    if _in_process(litellm, config.provider):
        return True
    kwargs: dict[str, Any] = dict(model=config.model, temperature=config.temperature, num_retries=0,
                                  max_tokens=min(config.max_tokens, 64), timeout=config.timeout,
                                  messages=[{"role": "user", "content": 'Answer with the JSON object {"ok": true}.'}],
                                  **config.extra)
    if _json_object_mode(litellm, config):
        kwargs["response_format"] = {"type": "json_object"}
    if config.api_base:
        kwargs["api_base"] = config.api_base
    t0 = time.perf_counter()
    try:
        _completion(litellm, kwargs, config.timeout)
    except Exception as err:  # noqa: BLE001 - classified below
        where = f"llm.model={config.model!r}" + (f", llm.api_base={config.api_base!r}" if config.api_base else "")
        if _is_retryable(err):
            log.warning("%s: the provider check before any work failed with a transient error (%s); going on: failed "
                        "requests become marked fallbacks, and llm.max_failure_ratio stops the run if they persist",
                        where, describe_error(err, 300))
            return False
        raise ConfigError(f"{where}: the provider check (one request, before any work) failed: {describe_error(err)}. "
                          "Check llm.model (a litellm model string 'provider/name'), llm.api_base and the API key "
                          "in the environment (e.g. OPENAI_API_KEY)") from None
    log.info("llm.model=%r answered the provider check in %.1f s", config.model, time.perf_counter() - t0)
    return True


def _retry_after(err: Exception) -> float | None:
    resp = getattr(err, "response", None)
    headers = getattr(resp, "headers", None) or {}
    value = headers.get("retry-after") or headers.get("Retry-After") if hasattr(headers, "get") else None
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


class LLMEffectEvaluator:
    """See the module docstring. ``budget``: the :class:`LLMBudget` its calls count against (shared by
    the evaluators of one run); default a new one of ``config``'s caps."""

    def __init__(self, config: LLMConfig = LLMConfig(), budget: LLMBudget | None = None):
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
        self.budget = budget if budget is not None else LLMBudget.from_config(config)
        self._lock = threading.Lock()
        self.cache = ResponseCache(config.cache_path) if config.cache_path else None
        self.json_object = self._use_json_object()
        self.use_n = self._supports_n()
        # one litellm call per batch of states (all choices in one answer), see the module docstring
        self.batch_requests = answers_batches(litellm, config.provider) and (self.use_n or config.n_samples == 1)
        self._pool = cf.ThreadPoolExecutor(config.concurrency, thread_name_prefix="gapl-llm")
        self._recent: collections.deque[bool] = collections.deque(maxlen=config.failure_window)  # True = fallback

    # ----------------------------------------------------------- provider capabilities
    def _supported_params(self) -> list[str] | None:
        return _supported_params(self.litellm, self.config)

    def _use_json_object(self) -> bool:
        return _json_object_mode(self.litellm, self.config)

    def _supports_n(self) -> bool:
        return "n" in (self._supported_params() or [])

    # ----------------------------------------------------------- one request
    def _kwargs(self, messages: list[dict], n: int) -> dict[str, Any]:
        """The ``litellm.completion`` arguments of one request."""
        cfg = self.config
        kwargs: dict[str, Any] = dict(model=cfg.model, messages=messages, temperature=cfg.temperature,
                                      max_tokens=cfg.max_tokens, timeout=cfg.timeout, num_retries=0, **cfg.extra)
        if n > 1:
            kwargs["n"] = n
        if self.json_object:
            kwargs["response_format"] = {"type": "json_object"}
        if cfg.api_base:
            kwargs["api_base"] = cfg.api_base
        return kwargs

    def _retry_delay(self, err: Exception, attempt: int) -> float | None:
        """Seconds to wait before retrying after transport error ``err`` on try ``attempt`` (0-based),
        or None when it is not retried (not retryable, or ``num_retries`` spent)."""
        cfg = self.config
        if not _is_retryable(err) or attempt >= cfg.num_retries:
            return None
        delay = cfg.backoff * (2**attempt)
        ra = _retry_after(err)
        if ra is not None:
            delay = max(delay, min(ra, 30.0))
        log.warning("LLM call failed (%s), retry %d/%d in %.1fs", describe_error(err, 200), attempt + 1,
                    cfg.num_retries, delay)
        return delay

    def _account(self, resp: Any, t0: float) -> None:
        """Count an answered call's latency, tokens and cost (litellm's ``completion_cost``)."""
        usage = getattr(resp, "usage", None)
        cost = 0.0
        if self.config.provider not in OFFLINE_PROVIDERS:
            try:
                cost = float(self.litellm.completion_cost(completion_response=resp) or 0.0)
            except Exception:  # noqa: BLE001 - price unknown
                cost = 0.0
        with self._lock:
            self.counters.latency_s += time.perf_counter() - t0
            self.counters.prompt_tokens += int(getattr(usage, "prompt_tokens", 0) or 0)
            self.counters.completion_tokens += int(getattr(usage, "completion_tokens", 0) or 0)
            self.counters.cost_usd += cost
        self.budget.add_cost(cost)

    def _wait_to_retry(self, err: Exception, attempt: int, t0: float, prompts: int) -> None:
        """After a failed try (started at ``t0``, carrying ``prompts`` prompts): count its latency and
        transport errors, then sleep :meth:`_retry_delay`; re-raises ``err`` when it is not retried."""
        with self._lock:
            self.counters.latency_s += time.perf_counter() - t0
            self.counters.transport_errors += prompts
        delay = self._retry_delay(err, attempt)
        if delay is None:
            raise err
        time.sleep(delay)

    def _request(self, messages: list[dict], n: int) -> tuple[list[str], dict]:
        """One litellm call with bounded retries; returns (choice texts, usage)."""
        cfg = self.config
        kwargs = self._kwargs(messages, n)
        attempt = 0
        while True:
            self.budget.reserve()  # raises _BudgetReached when a cap refuses this call
            t0 = time.perf_counter()
            with self._lock:
                self.counters.calls += 1
            try:
                resp = _completion(self.litellm, kwargs, cfg.timeout)
            except Exception as err:  # noqa: BLE001 - classified by _wait_to_retry
                self._wait_to_retry(err, attempt, t0, prompts=1)
                attempt += 1
                continue
            texts = [(c.message.content or "") for c in resp.choices]
            self._account(resp, t0)
            return texts, {"prompt_tokens": getattr(getattr(resp, "usage", None), "prompt_tokens", 0)}

    def _request_batch(self, prompts: list[str], n: int) -> tuple[list[list[str]], _BudgetReached | None]:
        """One batched litellm call for ``prompts`` (a backend that answers batches), with the retries of
        :meth:`_request`; every prompt counts as one call against the counters and the budget, as
        ``len(prompts)`` separate requests would.

        Returns:
            the ``n`` choice texts of each of the first ``len(texts)`` prompts, and the budget refusal
            of the rest (None when every prompt was sent).

        Raises:
            whatever the last try raised, once the transport retries are spent.
        """
        attempt, refused = 0, None
        while True:
            granted, refusal = self.budget.reserve_many(len(prompts))
            if refusal is not None:  # the prompts from the first refused one on are not sent
                prompts, refused = prompts[:granted], refusal
            if not prompts:
                return [], refused
            kwargs = self._kwargs([{"role": "user", "content": prompts[0]}], n)
            kwargs[BATCH_PROMPTS_PARAM] = prompts
            t0 = time.perf_counter()
            with self._lock:
                self.counters.calls += len(prompts)
            try:
                resp = _completion(self.litellm, kwargs, self.config.timeout)
                if len(resp.choices) != len(prompts) * n:
                    raise RuntimeError(f"a batched answer of {len(resp.choices)} choices to {len(prompts)} prompts "
                                       f"x n={n}")
            except Exception as err:  # noqa: BLE001 - classified by _wait_to_retry
                self._wait_to_retry(err, attempt, t0, prompts=len(prompts))
                attempt += 1
                continue
            texts = [(c.message.content or "") for c in resp.choices]
            self._account(resp, t0)
            return [texts[k * n:(k + 1) * n] for k in range(len(prompts))], refused

    def _sample(self, messages: list[dict]) -> list[str]:
        n = self.config.n_samples
        if self.use_n or n == 1:
            return self._request(messages, n)[0]
        texts: list[str] = []
        for _ in range(n):
            texts += self._request(messages, 1)[0]
        return texts

    # ----------------------------------------------------------- one state
    def _parse(self, text: str) -> np.ndarray:
        """Effects of one answer; any exception means an invalid answer (the caller counts it)."""
        return parse_effects(text, max_chars=self.config.max_answer_chars)[0]

    def _parse_all(self, texts: list[str]) -> list[np.ndarray]:
        """:meth:`_parse` of every text (a text repeated among them is parsed once); raises on the first
        invalid one."""
        seen: dict[str, np.ndarray] = {}
        out = []
        for t in texts:
            if t not in seen:
                seen[t] = self._parse(t)
            out.append(seen[t])
        return out

    def _valid_answers(self, texts: list[str]) -> tuple[list[np.ndarray], list[str]]:
        """The effects and texts of the answers among ``texts`` that validate; each invalid one is
        counted in ``parse_failures`` and logged (a text repeated among them is parsed once)."""
        good, valid_texts, seen = [], [], {}
        for t in texts:
            if t not in seen:
                try:
                    seen[t] = self._parse(t)
                except Exception as err:  # noqa: BLE001 - whatever goes wrong, an invalid answer
                    seen[t] = err
            result = seen[t]
            if isinstance(result, Exception):
                with self._lock:
                    self.counters.parse_failures += 1
                log.info("invalid LLM answer: %s", describe_error(result, 300))
            else:
                good.append(result)
                valid_texts.append(t)
        return good, valid_texts

    def _key(self, prompt: str) -> str:
        """The cache key of ``prompt``: the model, the message and the sampling parameters."""
        cfg = self.config
        params = {"temperature": cfg.temperature, "max_tokens": cfg.max_tokens, "n": cfg.n_samples,
                  "json_object": self.json_object, "api_base": cfg.api_base}
        return cache_key(cfg.model, [{"role": "user", "content": prompt}], params)

    def _cached(self, key: str) -> np.ndarray | None:
        """The cached effects of ``key``, or None: not cached, or a row that cannot be read (damaged
        bytes, texts that no longer validate): then a counted miss, and the row is replaced."""
        value, unreadable = self.cache.lookup(key)
        if value is not None:
            try:
                texts = value["texts"]
                if not isinstance(texts, list) or not texts:
                    raise ValueError("no texts")
                return np.mean(self._parse_all(texts), axis=0)
            except Exception as err:  # noqa: BLE001 - a damaged row is a miss, never a crash
                self.cache.discard(key, f"the cached answer does not validate ({describe_error(err, 120)})")
                unreadable = True
        if unreadable:
            with self._lock:
                self.counters.cache_unreadable += 1
        return None

    def evaluate_prompt(self, prompt: str) -> tuple[np.ndarray, bool]:
        """Effects ``[5, 4]`` (gapl signs) and validity for one prompt."""
        return self._evaluate_prompt(prompt)[:2]

    def _evaluate_prompt(self, prompt: str) -> tuple[np.ndarray, bool, bool]:
        """:meth:`evaluate_prompt` and whether a budget cap caused the fallback (``on_budget=fallback``;
        ``on_budget=stop`` raises :class:`LLMBudgetExceeded`)."""
        cfg = self.config
        messages = [{"role": "user", "content": prompt}]
        key = self._key(prompt)
        cached = self._lookup(key)
        if cached is not None:
            return cached, True, False
        for _ in range(cfg.parse_retries + 1):
            try:
                texts = self._sample(messages)
            except _BudgetReached as reached:
                return self._budget_fallback(reached)
            except Exception as err:  # noqa: BLE001 - retries exhausted
                log.warning("LLM request failed after retries: %s", describe_error(err, 300))
                break
            result = self._answered(key, texts)
            if result is not None:
                return result
        return self._fallback()

    def _lookup(self, key: str) -> np.ndarray | None:
        """The cached effects of ``key`` (a counted hit) or None (a counted miss)."""
        cached = self._cached(key) if self.cache is not None else None
        with self._lock:
            if cached is not None:
                self.counters.cache_hits += 1
            else:
                self.counters.cache_misses += 1
        return cached

    def _answered(self, key: str, texts: list[str]) -> tuple[np.ndarray, bool, bool] | None:
        """The result of the answers ``texts`` to the prompt of ``key`` (valid ones cached), or None
        when none validates."""
        good, valid_texts = self._valid_answers(texts)
        if not good:
            return None
        if self.cache is not None:
            self.cache.put(key, self.config.model, {"texts": valid_texts})
        return np.mean(good, axis=0), True, False

    def _budget_fallback(self, reached: _BudgetReached) -> tuple[np.ndarray, bool, bool]:
        """A budget cap refused the state's call: raise (``on_budget=stop``) or the counted fallback."""
        if self.config.on_budget == "stop":
            raise reached.error from None
        with self._lock:
            self.counters.budget_fallbacks += 1
            n_budget = self.counters.budget_fallbacks
        if n_budget == 1:
            log.warning("%s: llm.on_budget=fallback, so the states that need an LLM call get the marked "
                        "fallback (grounder-only utility) from now on", reached.error.args[0].split(";")[0])
        return np.zeros((N_ACTIONS, 4)), False, True

    def _fallback(self) -> tuple[np.ndarray, bool, bool]:
        """The marked fallback of a state without a valid answer, counted and logged."""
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
        return np.zeros((N_ACTIONS, 4)), False, False

    def _evaluate_batch(self, prompts: list[str]) -> list[tuple[np.ndarray, bool, bool]]:
        """:meth:`_evaluate_prompt` of each of ``prompts`` (distinct), with the misses sent as batched
        calls (:meth:`_request_batch`): one per round of answers, ``parse_retries`` more rounds for
        the prompts whose answers did not validate. Same results and counters as one
        :meth:`_evaluate_prompt` per prompt."""
        cfg = self.config
        keys = [self._key(p) for p in prompts]
        results: list[tuple[np.ndarray, bool, bool] | None] = [None] * len(prompts)
        pending = []
        for i, key in enumerate(keys):
            cached = self._lookup(key)
            if cached is not None:
                results[i] = (cached, True, False)
            else:
                pending.append(i)
        for _ in range(cfg.parse_retries + 1):
            if not pending:
                break
            try:
                answers, refused = self._request_batch([prompts[i] for i in pending], cfg.n_samples)
            except Exception as err:  # noqa: BLE001 - retries exhausted
                log.warning("LLM request failed after retries: %s", describe_error(err, 300))
                break
            sent, not_sent, pending = pending[:len(answers)], pending[len(answers):], []
            for i, texts in zip(sent, answers):
                results[i] = self._answered(keys[i], texts)
                if results[i] is None:
                    pending.append(i)
            for i in not_sent:  # refused by a budget cap: raise (on_budget=stop) or the budget fallback
                results[i] = self._budget_fallback(refused)
        for i in pending:
            results[i] = self._fallback()
        return results

    def evaluate(self, online_data: list[dict], horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Effects ``[B, 5, 4]`` and validity ``[B]`` for a batch of online-data dicts."""
        prompts = [build_prompt(d, horizon, json_object=self.json_object) for d in online_data]
        with self._lock:
            self.counters.steps += len(prompts)
        unique = list(dict.fromkeys(prompts))  # identical states in one batch: one request
        if self.batch_requests:
            results = dict(zip(unique, self._evaluate_batch(unique)))
        else:
            results = dict(zip(unique, self._pool.map(self._evaluate_prompt, unique)))
        effects = np.stack([results[p][0] for p in prompts]).astype(np.float32)
        valid = np.array([results[p][1] for p in prompts], dtype=bool)
        self._recent.extend(not results[p][1] for p in unique if not results[p][2])  # budget fallbacks: not failures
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
