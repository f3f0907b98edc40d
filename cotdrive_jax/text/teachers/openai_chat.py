"""Teacher backend for any OpenAI-compatible `/v1/chat/completions` endpoint.

OpenAI itself, or a local vLLM / llama.cpp / Ollama server: anything that speaks the
chat-completions protocol. Standard library only (urllib + threads): no `openai` package.

What it guarantees, because a teacher run is long, paid for, and gets interrupted:
- Transient failures are retried with exponential backoff and jitter: HTTP 429 (its
  Retry-After / retry-after-ms honoured), 5xx, refused or dropped connections, timeouts,
  and truncated or unparsable response bodies. Other 4xx (401 bad key, 400 bad request)
  fail at once with the server's own message. After `max_retries` retries the error
  names the URL and the last status.
- An endpoint that has never answered is not waited for: until the first HTTP response
  (of any status), a refused connection or an unresolvable host is retried only
  `connect_retries` times (default 2, a few seconds), so a wrong URL or a server that
  is not running fails in seconds, not after the full backoff. Once it has answered, a
  refused connection is a restart and gets the full `max_retries`.
- Every give-up is an OpenAIRequestError whose message is one line: the URL, what
  happened, and what to check (`check`: the server, the key, the model name, the
  timeout); build_dataset prints it as `error: ...` and exits 3, without a traceback.
- An answer that the caller's `validate` rejects (e.g. the dialogue's section parser
  raising SectionError, a ValueError) is appended to the conversation with the
  dialogue's correction message (which names what was wrong) and asked again, up to
  `max_reasks` times; then SectionError.
- Every answer that arrives is appended durably to the answer cache (if one is given)
  before it is used, keyed by a hash of model, sampling settings and the whole
  conversation. A cached answer is served without network, and goes through `validate`
  exactly like a fresh one: a rejected answer is recorded too, so a rerun replays the
  same re-asks from the cache instead of paying for them again.

`extra_body` (a dict, JSON text, or "@file.json"): more fields for every request body,
e.g. a local server's output constraint (llama.cpp: {"grammar": GBNF text}, see
text/grammar.py; vLLM: {"guided_regex": ...}). Part of the cache key and of `version`.

Configuration: arguments, else the environment: OPENAI_BASE_URL (default
https://api.openai.com/v1), OPENAI_MODEL (default gpt-4-turbo), OPENAI_API_KEY. A key is
required (a missing one is an error naming OPENAI_API_KEY); local servers accept any
value, so use e.g. `OPENAI_API_KEY=local` for them.
"""

from __future__ import annotations

import email.utils
import http.client
import json
import os
import random
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cotdrive_jax.text import dialogue
from cotdrive_jax.text.answer_cache import (
    AnswerCache,
    answer_key,
    canonical_json,
    messages_hash,
    open_cache,
    sha256_hex,
)
from cotdrive_jax.text.teachers.base import ChatTeacher

DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4-turbo"
# Statuses worth retrying besides every 5xx: 408 request timeout, 409 (OpenAI: "lock
# timeout"), 429 rate limit. Everything else in 4xx will fail the same way again.
_RETRY_4XX = frozenset({408, 409, 429})


class OpenAIConfigError(ValueError):
    """The backend is configured wrongly (no key, bad URL, bad numbers)."""


class OpenAIRequestError(RuntimeError):
    """The endpoint refused the request, or kept failing until retries ran out.

    str() is one line: the URL, what happened and, after "; check ", what to check.
    """

    def __init__(self, message: str, *, url: str, status: int | None,
                 check: str = "") -> None:
        message = " ".join(message.split())  # one line, whatever the server sent
        super().__init__(f"{message}; check {check}" if check else message)
        self.url = url
        self.status = status
        self.check = check


def what_to_check(status: int | None, kind: str = "") -> str:
    """What a user should look at after a failure with this HTTP status (None: no HTTP
    response; `kind` "connect", "timeout" or "protocol" says what went wrong instead)."""
    if status in (401, 403):
        return ("the API key (OPENAI_API_KEY or --option api_key=...) and that it may use "
                "this model")
    if status == 404:
        return ("the model name (--option model=... or OPENAI_MODEL; GET <base_url>/models "
                "lists the served ones) and that base_url ends in /v1")
    if status == 429:
        return "the account's rate limit and quota, or lower --option max_concurrency"
    if status is not None and status >= 500:
        return "the server's log (it failed on its side), then rerun to resume"
    if status is not None:
        return "the request options (model, max_tokens, temperature) against the server"
    if kind == "timeout":
        return ("that the server is answering (its log, its load), or raise "
                "--option timeout_s=...")
    if kind == "protocol":
        return ("that base_url (--option base_url=... or OPENAI_BASE_URL) is an "
                "OpenAI-compatible endpoint ending in /v1")
    return ("that the server is running and reachable there, and base_url "
            "(--option base_url=... or OPENAI_BASE_URL)")


class _Transient(Exception):
    """One failed attempt worth retrying; `wait_s` is the server's Retry-After, if any;
    `kind`: "http", "connect" (no connection), "timeout" or "protocol" (a broken body)."""

    def __init__(self, what: str, *, status: int | None = None,
                 wait_s: float | None = None, kind: str = "http") -> None:
        super().__init__(what)
        self.status = status
        self.wait_s = wait_s
        self.kind = kind


@dataclass(frozen=True)
class OpenAIConfig:
    base_url: str
    model: str
    api_key: str = field(repr=False)  # never printed: reprs end up in logs
    timeout_s: float = 60.0
    max_retries: int = 6
    connect_retries: int = 2
    backoff_s: float = 1.0
    max_backoff_s: float = 30.0
    temperature: float = 0.0
    max_tokens: int = 1024
    max_reasks: int = 2
    max_in_flight: int | None = None
    seed: int | None = None
    extra_body: Mapping[str, Any] | None = None

    @property
    def url(self) -> str:
        """The chat-completions URL (a base URL already ending in it is taken as is)."""
        base = self.base_url.rstrip("/")
        return base if base.endswith("/chat/completions") else base + "/chat/completions"


def resolve_config(*, base_url: str | None = None, model: str | None = None,
                   api_key: str | None = None, **numbers: Any) -> OpenAIConfig:
    """Fill unset fields from the environment and check every field."""
    base_url = base_url or os.environ.get("OPENAI_BASE_URL") or DEFAULT_BASE_URL
    model = model or os.environ.get("OPENAI_MODEL") or DEFAULT_MODEL
    api_key = api_key if api_key else os.environ.get("OPENAI_API_KEY", "")
    if not api_key.strip():
        raise OpenAIConfigError(
            "no API key for the openai teacher: set OPENAI_API_KEY (or pass api_key=...); "
            "local OpenAI-compatible servers (vLLM, llama.cpp) accept any value, "
            "e.g. OPENAI_API_KEY=local")
    if not base_url.startswith(("http://", "https://")):
        raise OpenAIConfigError(f"base_url / OPENAI_BASE_URL must start with http:// or "
                                f"https://, got {base_url!r}")
    numbers["extra_body"] = _extra_body(numbers.get("extra_body"))
    config = OpenAIConfig(base_url=base_url, model=model, api_key=api_key.strip(), **numbers)
    for name in ("timeout_s", "backoff_s", "max_backoff_s"):
        if not getattr(config, name) > 0:
            raise OpenAIConfigError(f"{name} must be > 0, got {getattr(config, name)!r}")
    for name in ("max_retries", "connect_retries", "max_reasks"):
        if int(getattr(config, name)) < 0:
            raise OpenAIConfigError(f"{name} must be >= 0, got {getattr(config, name)!r}")
    if int(config.max_tokens) < 1:
        raise OpenAIConfigError(f"max_tokens must be >= 1, got {config.max_tokens!r}")
    if config.max_in_flight is not None and int(config.max_in_flight) < 1:
        raise OpenAIConfigError(f"max_in_flight must be >= 1, got {config.max_in_flight!r}")
    return config


_OWN_FIELDS = ("model", "messages", "temperature", "max_tokens")


def _extra_body(value: Any) -> dict[str, Any] | None:
    """extra_body as a dict: given as one, as JSON text, or as "@path" to a JSON file."""
    if value is None or value == "" or value == {}:
        return None
    if isinstance(value, str):
        source = value
        try:
            text = Path(value[1:]).read_text() if value.startswith("@") else value
            value = json.loads(text)
        except (OSError, json.JSONDecodeError) as exc:
            raise OpenAIConfigError(f"extra_body {source[:80]!r}: not a JSON object or "
                                    f"@file of one ({exc})") from exc
    if not isinstance(value, Mapping):
        raise OpenAIConfigError(f"extra_body must be a JSON object, got "
                                f"{type(value).__name__}")
    clash = sorted(set(value) & set(_OWN_FIELDS))
    if clash:
        raise OpenAIConfigError(f"extra_body may not set {', '.join(clash)}: use the "
                                f"option of that name")
    return dict(value)


RETRY_AFTER_CAP = 4.0  # a server's Retry-After is obeyed up to this many max_backoff_s,
RETRY_AFTER_MAX_S = 120.0  # or this many seconds, whichever is longer


def _retry_after_s(headers: Mapping[str, str] | None) -> float | None:
    """Seconds the server asks us to wait: retry-after-ms, or Retry-After as seconds or
    an HTTP date; None when absent or unreadable."""
    if not headers:
        return None
    value = headers.get("retry-after-ms")
    if value:
        try:
            return max(0.0, float(value) / 1000.0)
        except ValueError:
            pass
    value = headers.get("retry-after")
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _server_message(body: bytes) -> str:
    """The `error.message` of an OpenAI error body, else the start of the body."""
    text = body.decode("utf-8", errors="replace")
    try:
        error = json.loads(text).get("error")
        message = error.get("message") if isinstance(error, dict) else error
        if message:
            return " ".join(str(message).split())
    except (json.JSONDecodeError, AttributeError):
        pass
    return " ".join(text.split())[:500] or "(empty body)"


def _answer_text(body: bytes) -> str:
    """choices[0].message.content of a completion; _Transient if the body is cut or not
    a completion (a proxy's error page, a half-sent response)."""
    try:
        payload = json.loads(body)
        message = payload["choices"][0]["message"]
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _Transient(f"unparsable response body ({exc}; {len(body)} bytes)",
                         kind="protocol") from exc
    except (KeyError, IndexError, TypeError) as exc:
        raise _Transient(f"response is not a chat completion (no choices[0].message): "
                         f"{body[:200]!r}", kind="protocol") from exc
    content = message.get("content") if isinstance(message, dict) else None
    # None: the model produced no text (e.g. it tried a tool call). Passed on as "" so
    # `validate` rejects it and the model is asked again, like any malformed answer.
    return content if isinstance(content, str) else ""


class OpenAIChatBackend:
    """A ChatBackend (see cotdrive_jax.text.dialogue) over one chat-completions endpoint.

    Thread-safe: ChatTeacher calls `chat` from several threads; `max_in_flight` bounds the
    HTTP requests in flight across all of them. Counters (`stats`) say how many requests,
    retries, re-asks and cache hits there were.
    """

    def __init__(self, config: OpenAIConfig, *, cache: AnswerCache | None = None,
                 prompt_version: str = "") -> None:
        self.config = config
        self.cache = cache
        self.name = f"openai:{config.model}"
        self.version = (f"openai:{config.model};temperature={config.temperature:g};"
                        f"max_tokens={config.max_tokens};prompts={prompt_version or 'none'}")
        if config.extra_body:
            self.version += f";extra={sha256_hex(canonical_json(config.extra_body))[:12]}"
        self._rng = random.Random(config.seed)
        self._rng_lock = threading.Lock()
        self._slots = (threading.BoundedSemaphore(config.max_in_flight)
                       if config.max_in_flight else None)
        self._stats_lock = threading.Lock()
        self._reached = False  # set by the first HTTP response, of any status
        self.stats = {"requests": 0, "retries": 0, "reasks": 0, "cache_hits": 0,
                      "answers": 0}

    def __repr__(self) -> str:
        return f"OpenAIChatBackend({self.config!r}, cache={self.cache and self.cache.path})"

    def _count(self, name: str) -> None:
        with self._stats_lock:
            self.stats[name] += 1

    # -- the ChatBackend method ------------------------------------------------------------
    def chat(self, messages: Sequence[Mapping[str, str]], *,
             validate: Callable[[str], object] | None = None) -> str:
        """The assistant's answer to `messages` (a list of {role, content} dicts).

        With `validate`, an answer it rejects with ValueError is sent back with the
        dialogue's correction message and asked again, up to `max_reasks` times; then
        SectionError (the last rejection chained).
        """
        conversation = [_check_message(m, i) for i, m in enumerate(messages)]
        if not conversation:
            raise ValueError("messages is empty: nothing to ask")
        first = len(conversation)

        def send(convo: list[dict[str, str]]) -> str:
            if len(convo) > first:  # a re-ask: the conversation grew by answer + correction
                self._count("reasks")
            return self.complete(convo)

        # One implementation of the ChatBackend re-ask contract, shared with other backends.
        return dialogue.ask_validated(send, conversation, validate,
                                      max_attempts=self.config.max_reasks + 1)

    def complete(self, messages: Sequence[Mapping[str, str]]) -> str:
        """One answer to exactly `messages`: from the cache, else from the endpoint (with
        retries), appended to the cache before it is returned."""
        config = self.config
        key = answer_key(model=config.model, temperature=config.temperature,
                         max_tokens=config.max_tokens, messages=messages,
                         extra=config.extra_body)
        if self.cache is not None:
            cached = self.cache.get(key)
            if cached is not None:
                self._count("cache_hits")
                return cached
        answer = self._post_with_retries(messages)
        if self.cache is not None:
            self.cache.put(key, model=config.model, messages_hash=messages_hash(messages),
                           answer=answer)
        self._count("answers")
        return answer

    # -- HTTP ------------------------------------------------------------------------------
    def _post_with_retries(self, messages: Sequence[Mapping[str, str]]) -> str:
        config = self.config
        body = json.dumps({**(config.extra_body or {}),
                           "model": config.model, "messages": list(messages),
                           "temperature": config.temperature,
                           "max_tokens": int(config.max_tokens)}).encode("utf-8")
        last: _Transient | None = None
        attempts = 0
        while True:
            if attempts:
                self._count("retries")
                time.sleep(self._delay_s(attempts - 1, last))
            attempts += 1
            try:
                return self._post_once(body)
            except _Transient as exc:
                last = exc
            # Never reached (a wrong URL, a server not started): give up soon.
            limit = (min(config.max_retries, config.connect_retries)
                     if last.kind == "connect" and not self._reached else config.max_retries)
            if attempts > limit:
                break
        status = f"HTTP {last.status}" if last.status else "no HTTP status"
        never = " (it never answered)" if not self._reached else ""
        raise OpenAIRequestError(
            f"POST {config.url} failed after {attempts} attempt(s){never}; last: "
            f"{status}: {last}", url=config.url, status=last.status,
            check=what_to_check(last.status, last.kind))

    def _delay_s(self, retry: int, last: _Transient | None) -> float:
        """Exponential backoff with 'equal jitter' (half fixed, half random: spreads the
        threads that failed together), unless the server said how long to wait."""
        if last is not None and last.wait_s is not None:
            # Honoured, but bounded: a Retry-After of an hour would stall the whole run.
            bound = max(RETRY_AFTER_MAX_S, RETRY_AFTER_CAP * self.config.max_backoff_s)
            return min(last.wait_s, bound)
        cap = min(self.config.max_backoff_s, self.config.backoff_s * 2.0 ** retry)
        with self._rng_lock:
            return cap / 2.0 + self._rng.uniform(0.0, cap / 2.0)

    def _post_once(self, body: bytes) -> str:
        config = self.config
        request = urllib.request.Request(
            config.url, data=body, method="POST",
            headers={"Content-Type": "application/json", "Accept": "application/json",
                     "Authorization": f"Bearer {config.api_key}"})
        if self._slots:
            self._slots.acquire()
        try:
            self._count("requests")
            with urllib.request.urlopen(request, timeout=config.timeout_s) as response:
                raw = response.read()
        except urllib.error.HTTPError as exc:
            self._reached = True
            status, message = exc.code, _server_message(_read_quietly(exc))
            if status >= 500 or status in _RETRY_4XX:
                raise _Transient(message, status=status,
                                 wait_s=_retry_after_s(exc.headers)) from exc
            raise OpenAIRequestError(
                f"POST {config.url} refused with HTTP {status}: {message}",
                url=config.url, status=status, check=what_to_check(status)) from exc
        except TimeoutError as exc:
            raise _Transient(f"no answer within timeout_s={config.timeout_s:g}",
                             kind="timeout") from exc
        except urllib.error.URLError as exc:  # refused, reset, DNS: reason says which
            if isinstance(exc.reason, TimeoutError):
                raise _Transient(f"no answer within timeout_s={config.timeout_s:g}",
                                 kind="timeout") from exc
            raise _Transient(f"connection failed: {exc.reason}", kind="connect") from exc
        except (http.client.HTTPException, ConnectionError, OSError) as exc:
            # IncompleteRead (body cut short), RemoteDisconnected, reset mid-body.
            raise _Transient(f"connection broke: {type(exc).__name__}: {exc}",
                             kind="protocol") from exc
        finally:
            if self._slots:
                self._slots.release()
        self._reached = True
        return _answer_text(raw)


def _read_quietly(exc: urllib.error.HTTPError) -> bytes:
    try:
        return exc.read()
    except (OSError, http.client.HTTPException):
        return b""


def _check_message(message: Mapping[str, str], index: int) -> dict[str, str]:
    if not isinstance(message, Mapping):
        raise TypeError(f"messages[{index}] must be a dict with role and content, "
                        f"got {type(message).__name__}")
    role, content = message.get("role"), message.get("content")
    if role not in ("system", "user", "assistant"):
        raise ValueError(f"messages[{index}].role must be system, user or assistant, "
                         f"got {role!r}")
    if not isinstance(content, str):
        raise ValueError(f"messages[{index}].content must be a string, got "
                         f"{type(content).__name__}")
    return {"role": role, "content": content}


def _prompt_version() -> str:
    """The dialogue templates' fingerprint: part of `version`, so annotations made with
    other prompts are never mistaken for these."""
    return dialogue.prompts().version


def make_openai_backend(*, base_url: str | None = None, model: str | None = None,
                        api_key: str | None = None, timeout_s: float = 60,
                        max_retries: int = 6, connect_retries: int = 2, backoff_s: float = 1.0,
                        max_backoff_s: float = 30, temperature: float = 0.0,
                        max_tokens: int = 1024, cache_path: str | os.PathLike | None = None,
                        max_reasks: int = 2, max_in_flight: int | None = None,
                        seed: int | None = None,
                        extra_body: Mapping[str, Any] | str | None = None
                        ) -> OpenAIChatBackend:
    """An OpenAIChatBackend from arguments and the environment (see the module doc).

    `cache_path`: JSONL answer cache (created if absent; reloaded, and a torn last line
    repaired, if present). `max_in_flight`: bound on concurrent HTTP requests (None: as
    many as callers' threads). `seed`: makes the backoff jitter reproducible.
    """
    config = resolve_config(base_url=base_url, model=model, api_key=api_key,
                            timeout_s=float(timeout_s), max_retries=int(max_retries),
                            connect_retries=int(connect_retries),
                            backoff_s=float(backoff_s), max_backoff_s=float(max_backoff_s),
                            temperature=float(temperature), max_tokens=int(max_tokens),
                            max_reasks=int(max_reasks),
                            max_in_flight=None if max_in_flight is None else int(max_in_flight),
                            seed=seed, extra_body=extra_body)
    cache = open_cache(cache_path) if cache_path is not None else None
    return OpenAIChatBackend(config, cache=cache, prompt_version=_prompt_version())


def make_openai_teacher(*, max_concurrency: int = 4, **backend_options: Any):
    """A ChatTeacher over an OpenAIChatBackend: `max_concurrency` scenes at a time, and at
    most that many HTTP requests in flight (unless `max_in_flight` says otherwise)."""
    if int(max_concurrency) < 1:
        raise OpenAIConfigError(f"max_concurrency must be >= 1, got {max_concurrency!r}")
    backend_options.setdefault("max_in_flight", int(max_concurrency))
    backend = make_openai_backend(**backend_options)  # first: a missing key is the error

    return ChatTeacher(backend, max_concurrency=int(max_concurrency))
