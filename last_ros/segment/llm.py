"""An OpenAI-compatible chat-completions client: GPT-4, vLLM, Ollama, llama.cpp.

POST {base_url}/chat/completions with the standard body, on httpx (a pooled,
well-kept HTTP client). Requests retry with exponential backoff on 429, 5xx,
timeouts and dropped connections (a Retry-After header is honoured), and every
successful reply is cached on disk under a key of endpoint, model, temperature
and messages, so a second run sends nothing. The API key is read from an
environment variable at request time, sent to the configured endpoint only
(a redirect is an error, never followed: it would carry the key elsewhere) and
never logged or written anywhere. A hostile or broken endpoint cannot hang or
flood a run: a reply is read as a stream and given up past `max_reply_bytes`
or past its deadline (`timeout_s` for the whole request; a read that waits
longer than that ends it too), and `cancel()` (Ctrl-C) stops every request
within a second, sending nothing new. The cache keeps its size under
`cache_max_mb`, dropping the oldest replies first.

Why httpx and not the `openai` package: openai's client sits on httpx and
would add its own retries and timeouts, but no bound on a reply's size or
total time; streaming on httpx gives both, with its redirect and connection
handling, and nothing more to install than httpx.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from ..options import option

DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "last_ros" / "llm"


class LLMError(RuntimeError):
    """The endpoint could not give a reply; `kind` names why (for the run's summary)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class LLMUnreachable(LLMError):
    """No endpoint to ask (a refused connection, no such host), or one that has given no reply to many episodes
    in a row: the run stops at once, naming it, instead of falling back episode by episode."""


class _Retry(Exception):
    """A failure worth another attempt (429, 5xx, a timeout, a dropped connection)."""

    def __init__(self, why: str, wait: float = 0.0):
        super().__init__(why)
        self.why, self.wait = why, wait


@dataclass
class LLMConfig:
    """The client's settings; each is a last-segment option (the llm backend's group)."""

    base_url: str = option("http://localhost:8000/v1", "the endpoint's base URL (any OpenAI-compatible "
                                                       "chat-completions server)")
    model: str = option("gpt-4", "the model to ask")
    api_key_env: str = option("OPENAI_API_KEY", "environment variable holding the API key (its value is never "
                                                "stored or logged; not needed locally)")
    concurrency: int = option(8, "requests in flight at once")
    timeout_s: float = option(120.0, "seconds per request, first byte to last", flag="--timeout")
    max_retries: int = option(5, "retries on 429, 5xx and timeouts")
    backoff_s: float = option(1.0, "first wait between retries, doubled each retry, with jitter (a Retry-After "
                                   "header wins)", flag="--backoff")
    temperature: float = option(0.0, "sampling temperature")
    cache_dir: Path | None = option(DEFAULT_CACHE, "reply cache folder", flag="--cache",
                                    none=("--no-cache", "neither read nor write the reply cache"))
    # a segmentation of a 300-step demonstration is a few KiB
    max_reply_bytes: int = option(1 << 18, "replies longer than this are failures, not read on")
    cache_max_mb: float = option(256.0, "cache size bound; the oldest replies go first")

    @property
    def endpoint(self) -> str:
        return self.base_url.rstrip("/") + "/chat/completions"

    def check(self) -> None:
        """ValueError naming the first setting that cannot work, before any request."""
        url = urlsplit(self.base_url)
        if url.scheme not in ("http", "https") or not url.hostname:
            raise ValueError(f"--base-url {self.base_url!r}: expected http(s)://host[:port]/path")
        if not self.timeout_s > 0:
            raise ValueError(f"--timeout {self.timeout_s}: must be > 0 seconds")
        if self.concurrency < 1 or self.max_retries < 0:
            raise ValueError("--concurrency must be >= 1 and --max-retries >= 0")
        if not self.cache_max_mb > 0 or self.max_reply_bytes < 1:
            raise ValueError("--cache-max-mb must be > 0")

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


def _cut(stream) -> None:
    """End a connection from another thread: its blocked read returns, and httpx raises."""
    try:
        stream.get_extra_info("socket").shutdown(socket.SHUT_RDWR)
    except (OSError, AttributeError):
        pass  # closed already


class ChatClient:
    def __init__(self, config: LLMConfig):
        import httpx

        config.check()
        self.config = config
        self.stats = ClientStats()
        self._cancel = threading.Event()
        self._cache_bytes: int | None = None
        self._live: set = set()  # the connections of requests in flight, cut by cancel() or their deadline
        # A new connection per request (no keep-alive): its socket is seen as it opens, so a deadline or a
        # cancel can cut it while it waits for headers, which httpx's per-read timeout cannot.
        self._http = httpx.Client(timeout=httpx.Timeout(config.timeout_s), follow_redirects=False,
                                  limits=httpx.Limits(max_connections=config.concurrency, max_keepalive_connections=0))

    def cancel(self) -> None:
        """Stop: requests in flight end at once (their connections are cut), none is sent after."""
        self._cancel.set()
        for stream in list(self._live):
            _cut(stream)

    def close(self) -> None:
        self._http.close()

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
                if isinstance(reply, str) and len(reply) <= self.config.max_reply_bytes:
                    self.stats.add(cache_hits=1)
                    return reply
            except (ValueError, KeyError, TypeError):
                pass  # a damaged or foreign cache entry is fetched again
        reply = self._post(messages)
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            tmp = cached.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
            entry = json.dumps({"model": self.config.model, "reply": reply}).encode()
            tmp.write_bytes(entry)
            tmp.replace(cached)  # atomic: concurrent runs never read half an entry
            self._bound_cache(len(entry))  # not a stat: another worker may have evicted it already
        return reply

    def _bound_cache(self, added: int) -> None:
        """Keep the cache under cache_max_mb, the oldest replies out first: its size is read once, then
        counted as replies are written."""
        limit = self.config.cache_max_mb * 1e6
        with self.stats.lock:
            if self._cache_bytes is None:
                self._cache_bytes = sum(size for _, size, _ in self._entries())
            else:
                self._cache_bytes += added
            if self._cache_bytes <= limit:
                return
            files = sorted(self._entries())
            total = sum(size for _, size, _ in files)
            for _, size, f in files:
                if total <= limit * 0.9:  # some room, so that the next writes do not each scan
                    break
                f.unlink(missing_ok=True)
                total -= size
            self._cache_bytes = total

    def _entries(self):
        """(mtime, size, path) of each cached reply; one that another run evicts meanwhile is skipped."""
        for f in Path(self.config.cache_dir).glob("*/*.json"):
            try:
                st = f.stat()
            except FileNotFoundError:
                continue
            yield st.st_mtime, st.st_size, f

    def _post(self, messages) -> str:
        cfg = self.config
        body = json.dumps({"model": cfg.model, "messages": messages, "temperature": cfg.temperature}).encode()
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(cfg.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        last = "no attempt"
        for attempt in range(cfg.max_retries + 1):
            if self._cancel.is_set():
                raise LLMError("cancelled", f"{cfg.endpoint}: cancelled")
            if attempt:
                self.stats.add(retries=1)
            self.stats.add(requests=1)
            wait = cfg.backoff_s * 2 ** attempt * (0.5 + random.random() / 2)
            try:
                return self._content(self._request(body, headers))
            except _Retry as exc:
                last, wait = exc.why, max(wait, exc.wait)
            if attempt < cfg.max_retries and self._cancel.wait(wait):
                raise LLMError("cancelled", f"{cfg.endpoint}: cancelled")
        kind = "http " + last.split()[1] if last.startswith("HTTP") else "timeout or connection"
        raise LLMError(kind, f"{cfg.endpoint}: gave up after {cfg.max_retries + 1} attempts ({last})")

    def _request(self, body: bytes, headers: dict) -> bytes:
        """One POST, its reply read as a stream within the size bound and the deadline."""
        import httpx

        cfg = self.config
        deadline = time.monotonic() + cfg.timeout_s
        mine, expired = [], threading.Event()

        def trace(event: str, info: dict):
            if event == "connection.connect_tcp.complete":
                mine.append(info["return_value"])
                self._live.add(info["return_value"])
                if self._cancel.is_set() or expired.is_set():
                    _cut(info["return_value"])

        def expire():
            expired.set()
            for stream in mine:
                _cut(stream)

        watchdog = threading.Timer(cfg.timeout_s, expire)  # the whole request's deadline, headers included
        watchdog.daemon = True
        watchdog.start()
        try:
            with self._http.stream("POST", cfg.endpoint, content=body, headers=headers,
                                   extensions={"trace": trace}) as response:
                code = response.status_code
                if response.is_redirect:
                    raise LLMError("redirect", f"{cfg.endpoint}: HTTP {code} to {response.headers.get('location')!r}, "
                                               "not followed (the API key goes to the configured endpoint only)")
                if code == 429 or code >= 500:
                    after = response.headers.get("Retry-After", "")
                    raise _Retry(f"HTTP {code}", float(after) if after.replace(".", "", 1).isdigit() else 0.0)
                data, size = [], 0
                for chunk in response.iter_bytes():
                    size += len(chunk)
                    if size > cfg.max_reply_bytes:
                        raise LLMError("reply too large", f"{cfg.endpoint}: reply larger than {cfg.max_reply_bytes} "
                                                          "bytes; not read further")
                    if self._cancel.is_set():
                        raise LLMError("cancelled", f"{cfg.endpoint}: cancelled")
                    if time.monotonic() > deadline:
                        raise _Retry(f"no whole reply within {cfg.timeout_s:g} s")
                    data.append(chunk)
        except (httpx.TimeoutException, httpx.TransportError) as exc:
            if self._cancel.is_set():
                raise LLMError("cancelled", f"{cfg.endpoint}: cancelled") from None
            if expired.is_set():
                raise _Retry(f"no whole reply within {cfg.timeout_s:g} s") from None
            if isinstance(exc, httpx.ConnectError):  # nothing listens there (or no such host): no retry helps
                raise LLMUnreachable("unreachable", f"{cfg.endpoint}: cannot connect ({exc}); is the server up, "
                                                    "and is this its URL (--endpoint)?") from None
            raise _Retry(f"{type(exc).__name__}: {exc}") from None
        finally:
            watchdog.cancel()
            for stream in mine:
                self._live.discard(stream)
        if code >= 400:
            detail = b"".join(data)[:200].decode(errors="replace")
            raise LLMError(f"http {code}", f"{cfg.endpoint}: HTTP {code}: {detail}")
        return b"".join(data)

    def _content(self, data: bytes) -> str:
        try:
            content = json.loads(data)["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError, RecursionError) as exc:
            raise LLMError("bad response", f"{self.config.endpoint}: not a chat-completions response "
                                           f"({type(exc).__name__})") from None
        if not isinstance(content, str):
            raise LLMError("bad response", f"{self.config.endpoint}: the reply's content is "
                                           f"{type(content).__name__}, not text")
        return content
