"""Who proposes the weights: a vision-language model behind an SDK, or an offline rule.

`Provider` is the small protocol the loop talks to: ``complete(request) -> Completion``. The
request carries the prompt text, the video frames as encoded images, and the reply's JSON schema;
the completion carries the reply's text (always re-validated by the loop, see `schema.parse_reply`).

- `OpenAIProvider`: chat completions through the official ``openai`` SDK, any base URL (OpenAI,
  Ollama, vLLM, LM Studio, llama.cpp server); images as base64 data URLs; the schema through
  ``response_format`` (``json_schema``, strict), or ``json_object``, or none.
- `AnthropicProvider`: the Messages API through the official ``anthropic`` SDK; images as base64
  image blocks; the schema as a forced tool's ``input_schema`` (default) or ``output_config``'s
  JSON-schema format.
- `OfflineProposer`: NOT a VLM. A deterministic, metrics-driven rule (elitist: it moves from the
  best-scoring weights so far) that answers in the same JSON, so the loop, files and reports run
  and compare where no VLM is configured. It never looks at the images.

API keys are read from the environment only, handed to the SDK client and never stored on the
provider, logged or written. Rate limits (429), 5xx and timeouts are retried by the SDKs with
exponential backoff (honouring Retry-After); `ProviderError` is raised when they give up.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import random
import time
from dataclasses import dataclass, field
from typing import Any, Protocol
from urllib.parse import urlsplit, urlunsplit

from dexmpc.cost.weights import ConfigError
from dexmpc.tasks.base import AdaptGoal, TaskError
from dexmpc.tasks.registry import get_task_class
from dexmpc.text import one_line
from dexmpc.vlm.schema import TERM_SPECS, TermRange, clip_weights, reply_json_schema, term_ranges

PLACEHOLDER_KEY = "not-needed"  # for local servers that take no key; never a real credential


@dataclass(frozen=True)
class ImagePart:
    data: bytes
    media_type: str  # "image/png" or "image/jpeg"
    name: str  # the file's name in the iteration folder

    def b64(self) -> str:
        return base64.b64encode(self.data).decode("ascii")


@dataclass
class Request:
    """One call: system prompt, user text with images, the reply schema; optionally a repair turn."""

    system: str
    user_text: str
    images: list[ImagePart]
    terms: tuple[str, ...]
    ranges: dict[str, TermRange] | None = None  # the task's allowed ranges (None: the generic ones)
    max_tokens: int = 2000
    schema_name: str = "weights_reply"
    prior_reply: str | None = None  # repair: the rejected reply ...
    repair_text: str | None = None  # ... and the message that asks for a fixed one
    context: dict = field(default_factory=dict)  # structured facts, for proposers that are not VLMs

    @property
    def schema(self) -> dict:
        return reply_json_schema(self.terms, ranges=self.ranges)

    def record(self) -> dict:
        """JSON-safe: the texts and schema verbatim, images as file references with hashes."""
        return {
            "system": self.system,
            "user_text": self.user_text,
            "images": [
                {"file": im.name, "media_type": im.media_type, "bytes": len(im.data), "sha256": _sha(im.data)}
                for im in self.images
            ],
            "schema_name": self.schema_name,
            "schema": self.schema,
            "max_tokens": self.max_tokens,
            "prior_reply": self.prior_reply,
            "repair_text": self.repair_text,
        }


@dataclass
class Completion:
    text: str
    model: str | None = None
    input_tokens: int | None = None
    output_tokens: int | None = None
    request_id: str | None = None
    stop_reason: str | None = None
    latency_s: float = 0.0
    problem: str | None = None  # the HTTP reply was not a readable API reply; text is its raw body


    @property
    def tokens(self) -> int:
        return int(self.input_tokens or 0) + int(self.output_tokens or 0)

    def record(self) -> dict:
        return {
            "model": self.model,
            "input_tokens": self.input_tokens,
            "output_tokens": self.output_tokens,
            "request_id": self.request_id,
            "stop_reason": self.stop_reason,
            "latency_s": self.latency_s,
            "problem": self.problem,
        }


class ProviderError(Exception):
    """The provider gave no reply (after the SDK's retries). fatal: retrying will not help."""

    def __init__(self, message: str, *, fatal: bool = False) -> None:
        super().__init__(message)
        self.fatal = fatal


class Provider(Protocol):
    name: str  # "openai", "anthropic", "offline"
    model: str
    is_vlm: bool
    label: str  # how reports name it

    def complete(self, request: Request) -> Completion: ...

    def describe(self) -> dict: ...


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def redact_url(url: str | None) -> str | None:
    """A base URL without user:password@ (never log credentials embedded in a URL)."""
    if not url:
        return url
    parts = urlsplit(url)
    if parts.username or parts.password:
        host = parts.hostname or ""
        if parts.port:
            host += f":{parts.port}"
        parts = parts._replace(netloc=host)
    return urlunsplit(parts)


SECRET_ENV_SUFFIXES = ("_API_KEY", "_AUTH_TOKEN")
_SECRET_ENV_NAMES: set[str] = set()  # key variables named with --api-key-env


def redact(text: str) -> str:
    """`text` with the value of every API-key environment variable replaced by [redacted]."""
    for name, value in os.environ.items():
        secret = name.endswith(SECRET_ENV_SUFFIXES) or name in _SECRET_ENV_NAMES
        if secret and len(value) >= 6 and value in text:
            text = text.replace(value, "[redacted]")
    return text


def _api_key(env_name: str, base_url: str | None, provider: str) -> str:
    _SECRET_ENV_NAMES.add(env_name)
    key = os.environ.get(env_name, "").strip()
    if key:
        return key
    if base_url:  # a local server (Ollama, vLLM, ...) usually needs no key
        return PLACEHOLDER_KEY
    raise ConfigError(
        f"{provider}: set the API key in the environment variable {env_name} (it is never read from files)"
    )


def _one_line(text: object, limit: int = 300) -> str:
    """An error's text for a message: one line, API keys redacted."""
    return one_line(redact(str(text)), limit)


def _sdk_error(exc: Exception, sdk: Any, provider: str) -> ProviderError:
    """Map an SDK exception to a ProviderError; 4xx other than 408/409/429 are fatal."""
    status = getattr(exc, "status_code", None)
    if isinstance(exc, sdk.APITimeoutError):
        return ProviderError(f"{provider}: request timed out after the SDK's retries")
    if isinstance(exc, sdk.APIConnectionError):
        return ProviderError(f"{provider}: cannot connect ({_one_line(exc)}) after the SDK's retries")
    if isinstance(exc, sdk.APIStatusError):
        message = _one_line(getattr(exc, "message", exc))
        fatal = status is not None and 400 <= status < 500 and status not in (408, 409, 429)
        return ProviderError(f"{provider}: HTTP {status}: {message}", fatal=fatal)
    return ProviderError(f"{provider}: {type(exc).__name__}: {_one_line(exc)}")


def _body_text(raw: Any) -> str:
    """The HTTP body of an SDK raw response (openai: a property, anthropic: a method)."""
    text = raw.text
    return text() if callable(text) else text


def _unreadable(provider: str, raw: Any, body: str, latency: float) -> Completion:
    """A completion for an HTTP 200 whose body is not the API's reply (not JSON, empty, a web page)."""
    kind = raw.headers.get("content-type", "no content type").split(";")[0].strip()
    shape = "an empty body" if not body.strip() else f"{len(body)} characters of {kind}"
    excerpt = f": {_one_line(body, 80)}" if body.strip() else ""
    problem = f"HTTP {raw.status_code} with {shape}, not a reply of the {provider} API{excerpt}"
    return Completion(text=body, latency_s=latency, problem=problem)


# what an SDK's parse of a malformed body raises: JSON errors, and attribute or type errors of a
# body whose JSON has the wrong shape (the SDKs build their models without validation)
_BAD_BODY = (ValueError, TypeError, AttributeError, KeyError, IndexError)


class OpenAIProvider:
    """Chat completions via the official ``openai`` SDK, at any OpenAI-compatible base URL.

    base_url: None uses the SDK's own (``OPENAI_BASE_URL`` or api.openai.com); give ``.../v1``.
    schema_mode: "json_schema" (strict structured outputs), "json_object" or "none" for servers
      without JSON modes; the reply is validated locally either way.
    """

    name = "openai"
    is_vlm = True

    def __init__(
        self,
        model: str,
        *,
        base_url: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        max_retries: int = 4,
        timeout_s: float = 120.0,
        schema_mode: str = "json_schema",
        image_detail: str = "auto",
        temperature: float | None = None,
    ) -> None:
        try:
            import openai
        except ImportError:
            raise ConfigError("the openai provider needs the openai package: pip install 'dexmpc[vlm]'") from None
        if schema_mode not in ("json_schema", "json_object", "none"):
            raise ConfigError(f"unknown schema mode {schema_mode!r} for openai (json_schema, json_object, none)")
        self._sdk = openai
        self.model = model
        self.schema_mode = schema_mode
        self.image_detail = image_detail
        self.temperature = temperature
        resolved = base_url or os.environ.get("OPENAI_BASE_URL") or None
        self._client = openai.OpenAI(
            api_key=_api_key(api_key_env, resolved, self.name),
            base_url=resolved,
            max_retries=max_retries,
            timeout=timeout_s,
        )
        self.base_url = redact_url(str(self._client.base_url))
        self._official = urlsplit(self.base_url or "").hostname == "api.openai.com"
        self.max_retries = max_retries
        self.timeout_s = timeout_s
        self.label = f"VLM {model} via OpenAI-compatible API at {self.base_url}"

    def describe(self) -> dict:
        return {
            "provider": self.name,
            "model": self.model,
            "is_vlm": True,
            "base_url": self.base_url,
            "schema_mode": self.schema_mode,
            "max_retries": self.max_retries,
            "timeout_s": self.timeout_s,
            "sdk": f"openai {getattr(self._sdk, '__version__', '?')}",
        }

    def messages(self, request: Request) -> list[dict]:
        content: list[dict] = [{"type": "text", "text": request.user_text}]
        for im in request.images:
            url = f"data:{im.media_type};base64,{im.b64()}"
            content.append({"type": "image_url", "image_url": {"url": url, "detail": self.image_detail}})
        out = [{"role": "system", "content": request.system}, {"role": "user", "content": content}]
        if request.repair_text is not None:
            out.append({"role": "assistant", "content": request.prior_reply or ""})
            out.append({"role": "user", "content": request.repair_text})
        return out

    def complete(self, request: Request) -> Completion:
        kwargs: dict[str, Any] = {"model": self.model, "messages": self.messages(request)}
        kwargs["max_completion_tokens" if self._official else "max_tokens"] = request.max_tokens
        if self.temperature is not None:
            kwargs["temperature"] = self.temperature
        if self.schema_mode == "json_schema":
            kwargs["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": request.schema_name, "schema": request.schema, "strict": True},
            }
        elif self.schema_mode == "json_object":
            kwargs["response_format"] = {"type": "json_object"}
        start = time.perf_counter()
        try:
            raw = self._client.chat.completions.with_raw_response.create(**kwargs)
        except self._sdk.APIError as exc:
            raise _sdk_error(exc, self._sdk, self.name) from None
        latency = time.perf_counter() - start
        body = _body_text(raw)
        try:
            response = raw.parse()
            if not isinstance(response, self._sdk.types.chat.ChatCompletion) or not response.choices:
                return _unreadable(self.name, raw, body, latency)
            choice = response.choices[0]
            message = choice.message
            text = message.content or ""
            refusal = getattr(message, "refusal", None)
        except (*_BAD_BODY, self._sdk.APIResponseValidationError):
            return _unreadable(self.name, raw, body, latency)
        if refusal and not text:
            text = f"(refused: {refusal})"
        usage = response.usage
        return Completion(
            text=text,
            model=response.model,
            input_tokens=getattr(usage, "prompt_tokens", None),
            output_tokens=getattr(usage, "completion_tokens", None),
            request_id=response.id,
            stop_reason=choice.finish_reason,
            latency_s=latency,
        )


TOOL_NAME = "submit_weights"


class AnthropicProvider:
    """The Messages API via the official ``anthropic`` SDK.

    schema_mode: "tool" (a forced tool whose input_schema is the reply schema; works with every
      tool-capable Claude model), "output_format" (``output_config.format`` JSON schema; numeric
      bounds moved into descriptions, as that mode does not take them) or "none".
    """

    name = "anthropic"
    is_vlm = True

    def __init__(
        self,
        model: str,
        *,
        base_url: str | None = None,
        api_key_env: str = "ANTHROPIC_API_KEY",
        max_retries: int = 4,
        timeout_s: float = 120.0,
        schema_mode: str = "tool",
        temperature: float | None = None,
    ) -> None:
        try:
            import anthropic
        except ImportError:
            raise ConfigError("the anthropic provider needs the anthropic package: pip install 'dexmpc[vlm]'") from None
        if schema_mode not in ("tool", "output_format", "none"):
            raise ConfigError(f"unknown schema mode {schema_mode!r} for anthropic (tool, output_format, none)")
        self._sdk = anthropic
        self.model = model
        self.schema_mode = schema_mode
        self.temperature = temperature
        resolved = base_url or os.environ.get("ANTHROPIC_BASE_URL") or None
        kwargs: dict[str, Any] = {"max_retries": max_retries, "timeout": timeout_s}
        if resolved:
            kwargs["base_url"] = resolved
        self._client = anthropic.Anthropic(api_key=_api_key(api_key_env, resolved, self.name), **kwargs)
        self.base_url = redact_url(str(self._client.base_url))
        self.max_retries = max_retries
        self.timeout_s = timeout_s
        self.label = f"VLM {model} via the Anthropic Messages API at {self.base_url}"

    def describe(self) -> dict:
        return {
            "provider": self.name,
            "model": self.model,
            "is_vlm": True,
            "base_url": self.base_url,
            "schema_mode": self.schema_mode,
            "max_retries": self.max_retries,
            "timeout_s": self.timeout_s,
            "sdk": f"anthropic {getattr(self._sdk, '__version__', '?')}",
        }

    def messages(self, request: Request) -> list[dict]:
        content: list[dict] = [{"type": "text", "text": request.user_text}]
        for im in request.images:
            content.append(
                {"type": "image", "source": {"type": "base64", "media_type": im.media_type, "data": im.b64()}}
            )
        out = [{"role": "user", "content": content}]
        if request.repair_text is not None:
            out.append({"role": "assistant", "content": [{"type": "text", "text": request.prior_reply or "(empty)"}]})
            out.append({"role": "user", "content": [{"type": "text", "text": request.repair_text}]})
        return out

    def complete(self, request: Request) -> Completion:
        kwargs: dict[str, Any] = {
            "model": self.model,
            "max_tokens": request.max_tokens,
            "system": request.system,
            "messages": self.messages(request),
        }
        if self.temperature is not None:
            kwargs["temperature"] = self.temperature
        if self.schema_mode == "tool":
            kwargs["tools"] = [
                {
                    "name": TOOL_NAME,
                    "description": "Submit the proposed cost weights, your observations and success criteria.",
                    "input_schema": request.schema,
                }
            ]
            kwargs["tool_choice"] = {"type": "tool", "name": TOOL_NAME}
        elif self.schema_mode == "output_format":
            schema = reply_json_schema(request.terms, numeric_bounds=False, ranges=request.ranges)
            kwargs["output_config"] = {"format": {"type": "json_schema", "schema": schema}}
        start = time.perf_counter()
        try:
            raw = self._client.messages.with_raw_response.create(**kwargs)
        except self._sdk.APIError as exc:
            raise _sdk_error(exc, self._sdk, self.name) from None
        latency = time.perf_counter() - start
        body = _body_text(raw)
        try:
            response = raw.parse()
            if not isinstance(response, self._sdk.types.Message) or not isinstance(response.content, list):
                return _unreadable(self.name, raw, body, latency)
            text = None
            for block in response.content:
                if getattr(block, "type", None) == "tool_use" and getattr(block, "name", None) == TOOL_NAME:
                    text = json.dumps(block.input)
                    break
            if text is None:
                text = "".join(getattr(b, "text", "") for b in response.content if getattr(b, "type", None) == "text")
        except (*_BAD_BODY, self._sdk.APIResponseValidationError):
            return _unreadable(self.name, raw, body, latency)
        usage = response.usage
        return Completion(
            text=text,
            model=response.model,
            input_tokens=getattr(usage, "input_tokens", None),
            output_tokens=getattr(usage, "output_tokens", None),
            request_id=response.id,
            stop_reason=response.stop_reason,
            latency_s=latency,
        )


# --- the offline, non-VLM proposer ---------------------------------------------------------------

OFFLINE_LABEL = "offline metrics-driven rule (NOT a vision-language model)"


def _scale(weights: dict, name: str, factor: float, *, components: tuple[int, ...] | None = None) -> None:
    if name not in weights:
        return
    value = weights[name]
    if isinstance(value, list):
        idx = components if components is not None else range(len(value))
        weights[name] = [v * factor if i in idx else v for i, v in enumerate(value)]
    else:
        weights[name] = value * factor


def _raise_floor(weights: dict, name: str, floor: float, *, components: tuple[int, ...] | None = None) -> None:
    """Make sure a term is on (at least `floor`), so multiplicative moves can act on it."""
    if name not in weights:
        return
    value = weights[name]
    if isinstance(value, list):
        idx = components if components is not None else range(len(value))
        weights[name] = [max(v, floor) if i in idx else v for i, v in enumerate(value)]
    else:
        weights[name] = max(value, floor)


MOVE_LEVELS = 3  # each move at full strength, then at the square root of its factor, then the 4th root


def _move(weights: dict, move: str, level: int = 0) -> dict:
    """One named change of the weights; level k softens its factor f to f ** (1 / 2**k)."""
    w = json.loads(json.dumps(weights))

    def f(factor: float) -> float:
        return factor ** (0.5**level)

    if move == "drive":  # rolling too slow: push the orientation target harder
        _raise_floor(w, "orientation", 1.0)
        _scale(w, "orientation", f(2.0))
    elif move == "grip":  # drops: hold the ball nearer the palm centre (a quadratic in metres: small), damp it
        _raise_floor(w, "in_hand", 10.0)
        _scale(w, "in_hand", f(10.0))
        _raise_floor(w, "linear_velocity", 1.0)
        _scale(w, "linear_velocity", f(2.0))
    elif move == "loosen":  # slow but safe: let the fingers leave the holding pose more
        _scale(w, "hold_ball", f(0.5))
    elif move == "calm":  # too fast or wild: less drive
        _scale(w, "orientation", f(0.5))
    elif move == "lift":  # flips too low: reward upward velocity and height
        _raise_floor(w, "height", 10.0)
        _scale(w, "height", f(3.0))
        if "linear_velocity" in w:
            lv = w["linear_velocity"]
            lv[2] = min(lv[2], -10.0) * f(2.0)
    elif move == "open":  # few flips: a flatter hand throws more
        _raise_floor(w, "flat_hand", 5.0)
        _scale(w, "flat_hand", f(2.0))
        _scale(w, "hold_ball", f(0.5))
    elif move == "grip_xy":  # flips drop off the side: hold x, y, not z
        _raise_floor(w, "in_hand", 10.0, components=(0, 1))
        _scale(w, "in_hand", f(3.0), components=(0, 1))
    else:
        raise ValueError(f"unknown move {move!r}")
    return w


def _perturb(weights: dict, rng: random.Random, sigma: float = 0.5) -> dict:
    """A log-normal step of every non-zero weight (the generic (1+1)-ES fallback)."""
    w = json.loads(json.dumps(weights))
    for name, value in w.items():
        if isinstance(value, list):
            w[name] = [v * math.exp(rng.gauss(0.0, sigma)) for v in value]
        else:
            w[name] = value * math.exp(rng.gauss(0.0, sigma))
    return w


def _metric(metrics: dict, key: str, default: float = 0.0) -> float:
    value = metrics.get(key)
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else default


def _adapt_goal(task: str) -> AdaptGoal | None:
    """The task's declared goal for the offline rule (None: an unknown task, or none declared)."""
    try:
        return get_task_class(task).adapt_goal
    except TaskError:
        return None


def _diagnose(task: str, metrics: dict) -> tuple[bool, list[str], str]:
    """(goal met, moves to try in order, diagnosis) from one run's metrics, by the rule the task's
    `adapt_goal` names."""
    drops = _metric(metrics, "drops_per_minute")
    goal = _adapt_goal(task)
    if goal is not None and goal.rule == "rotate":
        omega = _metric(metrics, "rotational_velocity_rad_s")
        text = f"rolling at {omega:.2f} rad/s (goal {goal.target:.1f}) with {drops:.1f} drops/min (goal <= 1)"
        if abs(omega - goal.target) <= 0.1 and drops <= 1.0:
            return True, ["calm"], text
        if omega > 1.2:
            return False, ["calm", "grip"], text
        if drops > 1.0:
            return False, ["grip", "drive", "loosen"], text
        return False, ["drive", "loosen", "grip"], text
    if goal is not None and goal.rule == "flip":
        height = _metric(metrics, "flip_height_m")
        flips = _metric(metrics, "flips_per_minute")
        target = goal.target
        text = (
            f"flips {height * 100:.1f} cm high (goal {target * 100:.0f}), {flips:.0f} flips/min, {drops:.1f} drops/min"
        )
        if height >= 0.8 * target and flips >= 30 and drops <= 5:
            return True, ["grip_xy"], text
        if drops > 10:
            return False, ["grip_xy", "lift", "open"], text
        if height < 0.8 * target:
            return False, ["lift", "open", "grip_xy"], text
        return False, ["open", "lift", "grip_xy"], text
    return False, [], "no rule for this task: random search"


class OfflineProposer:
    """A non-VLM proposer with the same interface: metrics-driven moves from the best weights so far.

    Iteration 1 proposes the template's neutral baseline. Later iterations diagnose the best run so
    far from its metrics (rolling: speed vs. 1 rad/s, drops; flipping: height, flips, drops) and
    apply the first move of the diagnosis not yet tried from those weights (e.g. "drive": double the
    orientation weight); moves already tried are retried softer (factor f -> sqrt(f) -> f ** 0.25);
    after that, a seeded log-normal perturbation ((1+1)-ES). It reads only ``request.context``
    (history and metrics), never the images, and is deterministic for a seed, so a resumed loop
    proposes what an uninterrupted one would.
    """

    name = "offline"
    is_vlm = False
    label = OFFLINE_LABEL

    def __init__(self, seed: int = 0) -> None:
        self.model = "metrics-rule-v1"
        self.seed = seed

    def describe(self) -> dict:
        return {"provider": self.name, "model": self.model, "is_vlm": False, "label": self.label, "seed": self.seed}

    def propose(self, context: dict) -> dict:
        terms = tuple(context["terms"])
        history = context.get("history", [])
        task = context["task"]
        ranges = term_ranges(task)
        if not history:
            weights = clip_weights(context["baseline"], terms, ranges)
            return {
                "observation": "",
                "previous_run_succeeded": None,
                "reasoning": f"{OFFLINE_LABEL}: iteration 1 uses the template's neutral baseline.",
                "success_criteria": self._criteria(task),
                "weights": weights,
            }
        best = max(history, key=lambda rec: rec["score"] if rec["score"] is not None else -math.inf)
        last = history[-1]
        goal_met, _moves, last_text = _diagnose(task, last["metrics"])
        _, moves, best_text = _diagnose(task, best["metrics"])
        tried = [rec["weights"] for rec in history]
        proposal, chosen = None, None
        # the first move of the diagnosis not yet tried from the best weights; once all were tried,
        # the same moves at softer levels (a failed step is retried smaller, as a step-size rule)
        for level in range(MOVE_LEVELS):
            for move in moves:
                candidate = clip_weights(_move(best["weights"], move, level), terms, ranges)
                if not any(_same(candidate, t) for t in tried):
                    proposal = candidate
                    chosen = move if level == 0 else f"{move} (softened, level {level})"
                    break
            if proposal is not None:
                break
        if proposal is None:
            rng = random.Random(self.seed * 1009 + len(history))
            proposal = clip_weights(_perturb(best["weights"], rng), terms, ranges)
            chosen = "random log-normal step"
        return {
            "observation": f"(no video watched) last run, iteration {last['iteration']}: {last_text}.",
            "previous_run_succeeded": goal_met,
            "reasoning": (
                f"{OFFLINE_LABEL}: best so far is iteration {best['iteration']} (score {best['score']:.3f}; "
                f"{best_text}); applying '{chosen}' to its weights."
            ),
            "success_criteria": self._criteria(task),
            "weights": proposal,
        }

    @staticmethod
    def _criteria(task: str) -> list[str]:
        goal = _adapt_goal(task)
        if goal is not None and goal.rule == "rotate":
            return [
                f"mean rotational velocity about the axis within 0.1 of {goal.target:.1f} rad/s",
                "at most 1 drop per minute",
            ]
        if goal is not None and goal.rule == "flip":
            return ["flip height >= 80% of the target", ">= 30 flips per minute", "<= 5 drops per minute"]
        return ["a higher task score than every earlier iteration"]

    def complete(self, request: Request) -> Completion:
        start = time.perf_counter()
        reply = self.propose(request.context)
        return Completion(
            text=json.dumps(reply), model=self.model, stop_reason="offline", latency_s=time.perf_counter() - start
        )


def _same(a: dict, b: dict) -> bool:
    for name in a:
        va, vb = a[name], b.get(name)
        if vb is None:
            return False
        la = va if isinstance(va, list) else [va]
        lb = vb if isinstance(vb, list) else [vb]
        if len(la) != len(lb):
            return False
        if any(not math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12) for x, y in zip(la, lb, strict=True)):
            return False
    return True


PROVIDERS = ("openai", "anthropic", "offline")


def make_provider(
    name: str,
    model: str | None,
    *,
    base_url: str | None = None,
    api_key_env: str | None = None,
    max_retries: int = 4,
    timeout_s: float = 120.0,
    schema_mode: str | None = None,
    temperature: float | None = None,
    seed: int = 0,
) -> Provider:
    """Build a provider by name; ConfigError (one line) for bad settings."""
    if name == "offline":
        if base_url:
            raise ConfigError("--base-url is for the openai and anthropic providers, not offline")
        return OfflineProposer(seed=seed)
    if not model:
        raise ConfigError(f"the {name} provider needs --model (e.g. gpt-4o, claude-sonnet-4-5, llava)")
    if name == "openai":
        return OpenAIProvider(
            model,
            base_url=base_url,
            api_key_env=api_key_env or "OPENAI_API_KEY",
            max_retries=max_retries,
            timeout_s=timeout_s,
            schema_mode=schema_mode or "json_schema",
            temperature=temperature,
        )
    if name == "anthropic":
        return AnthropicProvider(
            model,
            base_url=base_url,
            api_key_env=api_key_env or "ANTHROPIC_API_KEY",
            max_retries=max_retries,
            timeout_s=timeout_s,
            schema_mode=schema_mode or "tool",
            temperature=temperature,
        )
    raise ConfigError(f"unknown provider {name!r}; choose from {', '.join(PROVIDERS)}")


__all__ = [
    "OFFLINE_LABEL",
    "PROVIDERS",
    "TERM_SPECS",
    "AnthropicProvider",
    "Completion",
    "ImagePart",
    "OfflineProposer",
    "OpenAIProvider",
    "Provider",
    "ProviderError",
    "Request",
    "make_provider",
]
