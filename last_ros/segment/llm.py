"""An OpenAI-compatible chat-completions client: GPT-4, vLLM, Ollama, llama.cpp.

POST {base_url}/chat/completions with the standard body. Requests retry with
exponential backoff on 429, 5xx, timeouts and dropped connections (a
Retry-After header is honoured), and every successful reply is cached on disk
under a key of endpoint, model, temperature and messages, so a second run
sends nothing. The API key is read from an environment variable at request
time and never logged or written anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "last_ros" / "llm"


class LLMError(RuntimeError):
    """The endpoint could not give a reply; `kind` names why (for the run's summary)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass
class LLMConfig:
    base_url: str = "http://localhost:8000/v1"
    model: str = "gpt-4"
    api_key_env: str = "OPENAI_API_KEY"  # the variable's name; its value is never stored
    concurrency: int = 8
    timeout_s: float = 120.0
    max_retries: int = 5
    backoff_s: float = 1.0
    temperature: float = 0.0
    cache_dir: Path | None = DEFAULT_CACHE

    @property
    def endpoint(self) -> str:
        return self.base_url.rstrip("/") + "/chat/completions"


@dataclass
class ClientStats:
    requests: int = 0  # HTTP requests sent, retries included
    retries: int = 0
    cache_hits: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, **counts):
        with self.lock:
            for k, v in counts.items():
                setattr(self, k, getattr(self, k) + v)


class ChatClient:
    def __init__(self, config: LLMConfig):
        self.config = config
        self.stats = ClientStats()

    def _cache_file(self, messages) -> Path | None:
        if self.config.cache_dir is None:
            return None
        key = json.dumps({"endpoint": self.config.endpoint, "model": self.config.model,
                          "temperature": self.config.temperature, "messages": messages}, sort_keys=True)
        digest = hashlib.sha256(key.encode()).hexdigest()
        return Path(self.config.cache_dir) / digest[:2] / f"{digest}.json"

    def complete(self, messages: list[dict]) -> str:
        """The assistant's reply to `messages`, from the cache or the endpoint."""
        cached = self._cache_file(messages)
        if cached is not None and cached.is_file():
            try:
                reply = json.loads(cached.read_text())["reply"]
                self.stats.add(cache_hits=1)
                return reply
            except (ValueError, KeyError):
                pass  # a damaged cache entry is re-fetched
        reply = self._post(messages)
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            tmp = cached.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_text(json.dumps({"model": self.config.model, "reply": reply}))
            tmp.replace(cached)  # atomic: concurrent runs never read half an entry
        return reply

    def _post(self, messages) -> str:
        cfg = self.config
        body = json.dumps({"model": cfg.model, "messages": messages, "temperature": cfg.temperature}).encode()
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(cfg.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        last = "no attempt"
        for attempt in range(cfg.max_retries + 1):
            if attempt:
                self.stats.add(retries=1)
            self.stats.add(requests=1)
            wait = cfg.backoff_s * 2 ** attempt * (0.5 + random.random() / 2)
            try:
                request = urllib.request.Request(cfg.endpoint, data=body, headers=headers, method="POST")
                with urllib.request.urlopen(request, timeout=cfg.timeout_s) as response:
                    payload = json.loads(response.read())
                return payload["choices"][0]["message"]["content"]
            except urllib.error.HTTPError as exc:
                last = f"HTTP {exc.code}"
                if exc.code != 429 and exc.code < 500:
                    detail = exc.read()[:200].decode(errors="replace")
                    raise LLMError(f"http {exc.code}", f"{cfg.endpoint}: HTTP {exc.code}: {detail}") from None
                retry_after = exc.headers.get("Retry-After") if exc.headers else None
                if retry_after and retry_after.replace(".", "", 1).isdigit():
                    wait = max(wait, float(retry_after))
            except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError) as exc:
                last = f"{type(exc).__name__}: {getattr(exc, 'reason', exc)}"
            except (ValueError, KeyError, IndexError, TypeError) as exc:
                raise LLMError("bad response", f"{cfg.endpoint}: not a chat-completions response ({exc})") from None
            if attempt < cfg.max_retries:
                time.sleep(wait)
        kind = "http " + last.split()[1] if last.startswith("HTTP") else "timeout or connection"
        raise LLMError(kind, f"{cfg.endpoint}: gave up after {cfg.max_retries + 1} attempts ({last})")
