"""A typed Python client for the cogrl API, built on httpx.

    from cogrl.client import Client

    with Client("http://127.0.0.1:8000", api_key="cgrl_...") as api:
        job = api.submit(preset="formation-5", target=95)  # the library proposes the budget
        job = api.wait(job["id"], progress=lambda j: print(j["status"], j["progress"]["fraction"]))
        onnx = api.export(job["result"]["policy_id"], format="onnx")

- Every refusal raises a typed exception carrying the API's detail (`ApiError` and its
  subclasses: `ValidationError` lists the fields at fault, `RateLimited` and `Unavailable` carry
  `retry_after`).
- Timeouts are explicit: `timeout=` takes seconds or an `httpx.Timeout` (default 30 s, 5 s to
  connect) and every method that downloads takes its own.
- 429 and 503 are retried with exponential backoff (0.5 s, 1 s, 2 s, ... capped) or after the
  server's `Retry-After`, at most `max_retries` times. A lost connection or a timeout is retried
  only where repeating is harmless: reads, cancel, act, recommendations, and `submit`, which
  sends an `Idempotency-Key` (a fresh uuid4 per call, the same across that call's retries), so a
  retried submit never makes two jobs.

Bodies and answers are the API's JSON as plain dicts (the TypedDicts below name their main keys).
This module imports nothing from the service nor torch; numpy arrays given to `act` are sent
with `.tolist()`.
"""

from __future__ import annotations

import email.utils
import random
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypedDict

import httpx

__all__ = [
    "ApiError",
    "BadRequest",
    "Client",
    "Conflict",
    "ConnectionFailed",
    "Forbidden",
    "NotFound",
    "PayloadTooLarge",
    "QuotaExceeded",
    "RateLimited",
    "ServerError",
    "Unauthorized",
    "Unavailable",
    "ValidationError",
    "WaitTimeout",
]

DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)
TERMINAL = ("succeeded", "failed", "cancelled")
IDEMPOTENCY_HEADER = "Idempotency-Key"
USER_AGENT = "cogrl-client/0.1.0"


# --- what the API answers (the main keys; the dicts carry everything the API sends) -------------


class Selection(TypedDict, total=False):
    algorithm: str
    hyperparameters: dict[str, Any]
    source: str  # case | default | user | self_learning
    reason: str
    confidence: float
    neighbours: list[dict[str, Any]]
    portfolio: list[dict[str, Any]]
    user_overrides: list[str]
    ignored: list[str]  # recommendations only: job-body fields that do not bear on the choice
    # Warm start: the policy the runs start from (policy_id, case_id, job_id, why), or None
    # and warm_start_note says why not; warm_start_mode is auto | never | user.
    warm_start: dict[str, Any] | None
    warm_start_mode: str
    warm_start_note: str | None
    # The stop rule ({success_rate, confirm_episodes, patience, source: user | default} or None:
    # train to the cap), the budget proposed ({env_steps, cap, source: user | case | size, why,
    # ...}) and every reason of the choice (algorithm, hyperparameters, warm_start, target, budget).
    target: dict[str, Any] | None
    budget: dict[str, Any]
    why: dict[str, str]


class Progress(TypedDict, total=False):
    env_steps: int
    total_env_steps: int
    fraction: float
    latest_evaluation: dict[str, Any] | None
    target_success_rate: float | None  # percent; None: the runs train to the cap
    best_success_rate: float | None  # the best validation success of any restart so far
    eta_s: float | None  # seconds of training left; None until a restart reported its speed
    runs: list[dict[str, Any]]  # each with its `stop` ({reason, env_steps, target}) and `eta_s`


class Job(TypedDict, total=False):
    id: str
    status: str  # queued | running | succeeded | failed | cancelled
    spec: dict[str, Any]
    algorithm: str
    hyperparameters: dict[str, Any]
    selection: Selection
    budget: dict[str, int]  # env_steps: the cap per restart; schedule_env_steps
    target: dict[str, Any] | None  # the stop rule; None: train to the cap
    restarts: int
    seed: int
    device: str  # cpu | gpu: the queue its restarts train from
    progress: Progress
    result: dict[str, Any] | None  # restarts (each with its stop), aggregate, case, recall, ...
    error: str | None
    cancel_requested: bool


class Page(TypedDict):
    items: list[Any]
    total: int  # counted up to 10,000; total_exact is False when there are more
    total_exact: bool
    limit: int
    offset: int  # at most 10,000: go further with `next`
    next: str | None  # pass as `cursor` for the following page; None on the last


# --- errors ---------------------------------------------------------------------------------------


class ApiError(Exception):
    """A request the API refused (status >= 400), or one that never got an answer (status None).

    The API answers errors as RFC 9457 problem details (`application/problem+json`): `problem`
    is that body (type, title, status, detail, instance, and `errors` for a 422), `detail` its
    `detail` as sent, and `message` the readable summary (the API's `message` where it sends
    one). From a server older than problem details, a 422's `detail` is the list of field errors."""

    status: int | None = None

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        detail: Any = None,
        response: httpx.Response | None = None,
        problem: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        if status is not None:
            self.status = status
        self.detail = detail
        self.response = response
        self.problem = dict(problem) if problem is not None else None

    @property
    def type(self) -> str | None:
        """The problem's type: urn:cogrl:problem:<kind>, or about:blank (None: not a problem)."""
        return self.problem.get("type") if self.problem else None

    @property
    def retry_after(self) -> float | None:
        """Seconds the server asked to wait (`Retry-After`), if it said."""
        return _retry_after(self.response) if self.response is not None else None

    def __str__(self) -> str:
        return f"{self.status} {self.message}" if self.status is not None else self.message


class BadRequest(ApiError):
    status = 400


class Unauthorized(ApiError):
    status = 401


class Forbidden(ApiError):
    status = 403


class NotFound(ApiError):
    status = 404


class Conflict(ApiError):
    """409: a self-learning cycle is already under way, or an Idempotency-Key reused with another body."""

    status = 409


class PayloadTooLarge(ApiError):
    status = 413


class ValidationError(ApiError):
    """422: `errors` are the API's field errors ({loc, field, msg, type}); `fields` their names."""

    status = 422

    @property
    def errors(self) -> list[dict[str, Any]]:
        return _field_errors(self.problem, self.detail) or []

    @property
    def fields(self) -> list[str]:
        return [e.get("field") or ".".join(str(p) for p in e.get("loc", [])) for e in self.errors]


class RateLimited(ApiError):
    """429 after the retries: the key's requests a minute are spent; see `retry_after`."""

    status = 429


class QuotaExceeded(RateLimited):
    """429 for a key's compute quota (runs or agent-steps in flight, jobs a day; header
    `X-Cogrl-Quota`): waiting seconds does not free it, so it is raised at once, never retried."""


class Unavailable(ApiError):
    """503 after the retries: the server is busy or its database is away; see `retry_after`."""

    status = 503


class ServerError(ApiError):
    """Another 5xx: a bug or an outage on the server's side."""


class ConnectionFailed(ApiError):
    """No answer: the connection failed or timed out (after the retries where they are safe).
    The httpx exception is the `__cause__`."""


class WaitTimeout(ApiError, TimeoutError):
    """`wait` gave up before the job (or cycle) ended; `last` is its latest state."""

    def __init__(self, message: str, last: Mapping[str, Any]) -> None:
        super().__init__(message)
        self.last = last


QUOTA_HEADER = "X-Cogrl-Quota"  # names the quota a 429 is for (app.jobs.quotas)

_BY_STATUS: dict[int, type[ApiError]] = {
    c.status: c
    for c in (
        BadRequest,
        Unauthorized,
        Forbidden,
        NotFound,
        Conflict,
        PayloadTooLarge,
        ValidationError,
        RateLimited,
        Unavailable,
    )
}


def _field_errors(problem: Mapping[str, Any] | None, detail: Any) -> list[dict[str, Any]] | None:
    """A 422's field errors: the problem's `errors`, or (from a server older than problem
    details) its `detail` list; None when it has neither."""
    if problem is not None and isinstance(problem.get("errors"), list):
        return list(problem["errors"])
    return list(detail) if isinstance(detail, list) else None


def error_from(response: httpx.Response) -> ApiError:
    """The typed exception for a response with status >= 400."""
    try:
        body = response.json()
    except ValueError:
        body = None
    detail = (
        body.get("detail")
        if isinstance(body, dict)
        else (body if body is not None else response.text)
    )
    message = body.get("message") if isinstance(body, dict) else None
    fields = _field_errors(body if isinstance(body, dict) else None, detail)
    if not message:
        if fields is not None:
            message = "; ".join(
                f"{e.get('field', e.get('loc'))}: {e.get('msg')}" if isinstance(e, dict) else str(e)
                for e in fields
            )
        else:
            message = str(detail or response.reason_phrase)
    status = response.status_code
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else ApiError)
    if status == 429 and response.headers.get(QUOTA_HEADER):
        cls = QuotaExceeded
    problem = body if isinstance(body, dict) and "status" in body and "title" in body else None
    return cls(message, status=status, detail=detail, response=response, problem=problem)


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    if value is None:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _jsonable(value: Any) -> Any:
    """numpy arrays and scalars (anything with .tolist()) as lists; containers recursively."""
    if isinstance(value, Mapping):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def _body(body: Mapping[str, Any] | None, **fields: Any) -> dict[str, Any]:
    out = dict(body or {})
    warm = fields.pop("warm_start", None)
    if warm is not None:  # "auto", "never", or a policy id
        out["warm_start"] = warm if warm in ("auto", "never") else {"policy": warm}
    env_steps = fields.pop("env_steps", None)
    if env_steps is not None:
        out["budget"] = {**out.get("budget", {}), "env_steps": env_steps}
    target = fields.pop("target", None)
    if target is not None:  # a percent, "none", or the whole {success_rate, ...} object
        out["target"] = (
            {"success_rate": target} if isinstance(target, int | float) else _jsonable(target)
        )
    out.update({k: v for k, v in fields.items() if v is not None})
    return out


_DEFAULT = object()


class Client:
    """The cogrl API. `base_url` like "http://127.0.0.1:8000"; `api_key` a `cgrl_...` key (None
    for an open local server). `transport` replaces httpx's (tests, proxies, ASGI apps)."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        *,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        max_retries: int = 4,
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        max_retry_after_s: float = 120.0,
        transport: httpx.BaseTransport | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        if max_retries < 0:
            raise ValueError("max_retries must be >= 0")
        hdrs = {"User-Agent": USER_AGENT, **(headers or {})}
        if api_key:
            hdrs["Authorization"] = f"Bearer {api_key}"
        self.base_url = base_url
        self.max_retries, self.backoff_s, self.max_backoff_s = max_retries, backoff_s, max_backoff_s
        self.max_retry_after_s = max_retry_after_s
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        self._http = httpx.Client(
            base_url=base_url, headers=hdrs, timeout=self.timeout, transport=transport
        )
        self._sleep: Callable[[float], None] = time.sleep

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    # --- the one place requests are made ------------------------------------------------------

    def _delay(self, attempt: int) -> float:
        """Exponential backoff with jitter: about backoff_s * 2**attempt, at most max_backoff_s."""
        return min(self.max_backoff_s, self.backoff_s * 2**attempt) * random.uniform(0.5, 1.0)

    def request(
        self,
        method: str,
        path: str,
        *,
        json: Any = None,
        params: Mapping[str, Any] | None = None,
        headers: Mapping[str, str] | None = None,
        retry_transport: bool = False,
        timeout: float | httpx.Timeout | None | object = _DEFAULT,
    ) -> httpx.Response:
        """Send one request, retrying 429 and 503 (and, with `retry_transport`, lost connections and
        timeouts); answer the response, or raise the typed error for a status >= 400."""
        params = {k: v for k, v in (params or {}).items() if v is not None}
        kwargs: dict[str, Any] = {} if timeout is _DEFAULT else {"timeout": timeout}
        attempt = 0
        while True:
            try:
                resp = self._http.request(
                    method, path, json=json, params=params, headers=headers, **kwargs
                )
            except httpx.TransportError as exc:
                if not retry_transport or attempt >= self.max_retries:
                    raise ConnectionFailed(f"{method} {path}: {type(exc).__name__}: {exc}") from exc
                delay = self._delay(attempt)
            else:
                if resp.status_code < 400:
                    return resp
                error = error_from(resp)
                if (
                    resp.status_code not in (429, 503)
                    or isinstance(error, QuotaExceeded)
                    or attempt >= self.max_retries
                ):
                    raise error
                wait = error.retry_after
                delay = (
                    min(wait, self.max_retry_after_s) if wait is not None else self._delay(attempt)
                )
            attempt += 1
            self._sleep(delay)

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    def _bytes(
        self,
        path: str,
        params: Mapping[str, Any] | None,
        to: str | Path | None,
        timeout: float | httpx.Timeout | None | object,
    ) -> bytes:
        content = self.request(
            "GET", path, params=params, retry_transport=True, timeout=timeout
        ).content
        if to is not None:
            Path(to).write_bytes(content)
        return content

    # --- jobs: the online process -------------------------------------------------------------

    def submit(
        self,
        body: Mapping[str, Any] | None = None,
        *,
        preset: str | None = None,
        task: Mapping[str, Any] | None = None,
        environment: Mapping[str, Any] | None = None,
        algorithm: str | None = None,
        hyperparameters: Mapping[str, Any] | None = None,
        env_steps: int | None = None,
        target: float | str | Mapping[str, Any] | None = None,
        restarts: int | None = None,
        seed: int | None = None,
        eval_episodes: int | None = None,
        warm_start: str | None = None,
        device: str | None = None,
        idempotency_key: str | None = None,
    ) -> Job:
        """Submit a job (202): the body of POST /v1/jobs, or its fields as arguments (they
        override the body's; `env_steps` is `budget.env_steps`, the cap per restart, and left
        out the library proposes a budget; `target` a success rate in percent, "none" to train
        to the cap, or the whole target object; `warm_start` is "auto", "never" or the id of a
        policy to fine-tune; `device` "cpu" or "gpu", the queue the restarts train from). Sends
        an Idempotency-Key (a new uuid4 unless given), the same on every retry of this call: it
        makes at most one job."""
        payload = _body(
            body,
            preset=preset,
            task=task,
            environment=environment,
            algorithm=algorithm,
            hyperparameters=hyperparameters,
            env_steps=env_steps,
            target=target,
            restarts=restarts,
            seed=seed,
            eval_episodes=eval_episodes,
            warm_start=warm_start,
            device=device,
        )
        key = idempotency_key or str(uuid.uuid4())
        return self._json(
            "POST",
            "/v1/jobs",
            json=payload,
            headers={IDEMPOTENCY_HEADER: key},
            retry_transport=True,
        )

    def get_job(self, job_id: str) -> Job:
        """Status, live progress and, at the end, the result."""
        return self._json("GET", f"/v1/jobs/{job_id}", retry_transport=True)

    def list_jobs(
        self,
        limit: int = 20,
        offset: int = 0,
        status: str | None = None,
        cursor: str | None = None,
    ) -> Page:
        """One page of jobs, newest first (a key's own; an admin's: all); `cursor` is a page's `next`."""
        return self._json(
            "GET",
            "/v1/jobs",
            params={"limit": limit, "offset": offset, "status": status, "cursor": cursor},
            retry_transport=True,
        )

    def iter_jobs(self, status: str | None = None, page_size: int = 100) -> Iterator[Job]:
        """Every job, newest first, page by page (by cursor, so past any offset bound)."""
        return self._pages(lambda cursor: self.list_jobs(page_size, status=status, cursor=cursor))

    def _pages(self, fetch: Callable[[str | None], Page]) -> Iterator[Any]:
        """Every item of a listing, following each page's `next`."""
        cursor: str | None = None
        while True:
            page = fetch(cursor)
            yield from page["items"]
            cursor = page.get("next")
            if not cursor or not page["items"]:
                return

    def cancel(self, job_id: str) -> Job:
        """Cancel: queued restarts stop now, running ones at their next progress report."""
        return self._json("POST", f"/v1/jobs/{job_id}/cancel", retry_transport=True)

    def metrics(self, job_id: str) -> dict[str, Any]:
        """Every restart's training metrics as series (loss, epsilon, ... against env steps)."""
        return self._json("GET", f"/v1/jobs/{job_id}/metrics", retry_transport=True)

    def curves(self, job_id: str) -> dict[str, Any]:
        """Learning curves of every restart: {"job_id", "restarts": [{"restart", "curve": [...]}]}."""
        return self._json("GET", f"/v1/jobs/{job_id}/curves", retry_transport=True)

    def wait(
        self,
        job: str | Mapping[str, Any],
        *,
        timeout: float | None = None,
        poll_s: float = 1.0,
        progress: Callable[[Job], None] | None = None,
    ) -> Job:
        """Poll until the job is succeeded, failed or cancelled and answer its last state (check
        `status`; a failed job is not an exception). `progress(job)` is called after every poll.
        Raises WaitTimeout past `timeout` seconds (None: wait as long as it takes)."""
        job_id = job if isinstance(job, str) else job["id"]
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            state = self.get_job(job_id)
            if progress is not None:
                progress(state)
            if state["status"] in TERMINAL:
                return state
            if deadline is not None and time.monotonic() + poll_s > deadline:
                raise WaitTimeout(
                    f"job {job_id} still {state['status']} after {timeout:g} s", state
                )
            self._sleep(poll_s)

    # --- the case library, the registry, the presets -------------------------------------------

    def list_cases(
        self,
        limit: int = 50,
        offset: int = 0,
        status: Literal["active", "quarantined"] | None = None,
        cursor: str | None = None,
    ) -> Page:
        return self._json(
            "GET",
            "/v1/cases",
            params={"limit": limit, "offset": offset, "status": status, "cursor": cursor},
            retry_transport=True,
        )

    def get_case(self, case_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/cases/{case_id}", retry_transport=True)

    def case_results(self, case_id: str) -> list[dict[str, Any]]:
        """Every result that competed for the case, oldest first, with outcome, reason and provenance
        (the API answers a page at a time; this follows the pages)."""

        def page(cursor: str | None) -> Page:
            params = {"limit": 200, "cursor": cursor}
            path = f"/v1/cases/{case_id}/results"
            return self._json("GET", path, params=params, retry_transport=True)

        return list(self._pages(page))

    def case_events(self, case_id: str) -> list[dict[str, Any]]:
        """The case's audit trail (quarantine, restore, import)."""
        return self._json("GET", f"/v1/cases/{case_id}/events", retry_transport=True)["items"]

    def quarantine_case(self, case_id: str, reason: str) -> dict[str, Any]:
        """Take a case out of selection (admin)."""
        return self._json(
            "POST", f"/v1/cases/{case_id}/quarantine", json={"reason": reason}, retry_transport=True
        )

    def restore_case(self, case_id: str, reason: str) -> dict[str, Any]:
        """Put a quarantined case back (admin)."""
        return self._json(
            "POST", f"/v1/cases/{case_id}/restore", json={"reason": reason}, retry_transport=True
        )

    def recommend(
        self,
        body: Mapping[str, Any] | None = None,
        *,
        preset: str | None = None,
        task: Mapping[str, Any] | None = None,
        environment: Mapping[str, Any] | None = None,
        algorithm: str | None = None,
        hyperparameters: Mapping[str, Any] | None = None,
        warm_start: str | None = None,
        env_steps: int | None = None,
        target: float | str | Mapping[str, Any] | None = None,
    ) -> Selection:
        """What cognitive control would choose, without running anything, the policy to start
        from, the target and the budget included (`env_steps` a cap, `target` as in `submit`).
        A job's whole body is accepted; the fields that do not bear on the choice come back in
        `ignored`."""
        payload = _body(
            body,
            preset=preset,
            task=task,
            environment=environment,
            algorithm=algorithm,
            hyperparameters=hyperparameters,
            warm_start=warm_start,
            env_steps=env_steps,
            target=target,
        )
        return self._json("POST", "/v1/recommendations", json=payload, retry_transport=True)

    def algorithms(self) -> list[dict[str, Any]]:
        """The registry: each algorithm with its hyperparameter space and defaults."""
        return self._json("GET", "/v1/algorithms", retry_transport=True)["items"]

    def presets(self) -> list[dict[str, Any]]:
        return self._json("GET", "/v1/presets", retry_transport=True)["items"]

    # --- policies ------------------------------------------------------------------------------

    def get_policy(self, policy_id: str) -> dict[str, Any]:
        """A trained policy: its job, algorithm, hyperparameters and validation metrics."""
        return self._json("GET", f"/v1/policies/{policy_id}", retry_transport=True)

    def list_policies(
        self,
        limit: int = 50,
        offset: int = 0,
        cursor: str | None = None,
        *,
        algorithm: str | None = None,
        name: str | None = None,
        tag: str | None = None,
        case: str | None = None,
        job: str | None = None,
        alias: str | None = None,
    ) -> Page:
        """One page of the policies this key may see (its own and published ones; an admin's:
        all), newest first; filtered by algorithm, name, tag, case (whose job filed into it), job
        or alias ("champion": every active case's incumbent)."""
        params = {"limit": limit, "offset": offset, "cursor": cursor, "algorithm": algorithm}
        params |= {"name": name, "tag": tag, "case": case, "job": job, "alias": alias}
        return self._json("GET", "/v1/policies", params=params, retry_transport=True)

    def iter_policies(
        self,
        page_size: int = 100,
        *,
        algorithm: str | None = None,
        name: str | None = None,
        tag: str | None = None,
        case: str | None = None,
        job: str | None = None,
        alias: str | None = None,
    ) -> Iterator[dict[str, Any]]:
        """Every policy list_policies lists with these filters, page by page (by cursor)."""

        def page(cursor: str | None) -> Page:
            return self.list_policies(
                page_size,
                cursor=cursor,
                algorithm=algorithm,
                name=name,
                tag=tag,
                case=case,
                job=job,
                alias=alias,
            )

        return self._pages(page)

    def update_policy(
        self, policy_id: str, *, name: str | None = None, tags: Sequence[str] | None = None
    ) -> dict[str, Any]:
        """Rename or tag a policy (its owner, or an admin): a new name gives it the next version
        under that name; `tags` replaces all of them. What is left None stays as it is."""
        body: dict[str, Any] = {}
        if name is not None:
            body["name"] = name
        if tags is not None:
            body["tags"] = list(tags)
        # Safe to repeat: the same name again is no new version, the same tags no change.
        return self._json("PATCH", f"/v1/policies/{policy_id}", json=body, retry_transport=True)

    def publish_policy(self, policy_id: str) -> dict[str, Any]:
        """Share a policy with every key: any may read it and start from it (admin)."""
        return self._json("POST", f"/v1/policies/{policy_id}/publish", retry_transport=True)

    def unpublish_policy(self, policy_id: str) -> dict[str, Any]:
        """Make a policy its owner's again; copies made meanwhile stay (admin)."""
        return self._json("POST", f"/v1/policies/{policy_id}/unpublish", retry_transport=True)

    def download_checkpoint(
        self,
        policy_id: str,
        to: str | Path | None = None,
        *,
        timeout: float | httpx.Timeout | None | object = _DEFAULT,
    ) -> bytes:
        """The trained weights, a safetensors file (learn.training.load_policy reads it).
        Written to `to` as well when given."""
        return self._bytes(f"/v1/policies/{policy_id}/checkpoint", None, to, timeout)

    def export(
        self,
        policy_id: str,
        format: Literal["onnx", "torchscript"] = "onnx",
        to: str | Path | None = None,
        *,
        timeout: float | httpx.Timeout | None | object = _DEFAULT,
        wait_s: float = 120.0,
    ) -> bytes:
        """The policy as an ONNX model (or TorchScript): (grid, vec, adj) to Q-values or logits per
        agent, with the observation spec in its metadata. Written to `to` as well when given.

        A policy made before exports existed answers 202 while a worker converts it: polled after
        its Retry-After for up to `wait_s` seconds (then Unavailable). One that cannot be exported
        raises ValidationError (422) saying why."""
        path, deadline = f"/v1/policies/{policy_id}/export", time.monotonic() + wait_s
        while True:
            resp = self.request(
                "GET", path, params={"format": format}, retry_transport=True, timeout=timeout
            )
            if resp.status_code != 202:
                break
            delay = _retry_after(resp) or 2.0
            if time.monotonic() + delay > deadline:
                raise Unavailable(
                    f"the {format} file of policy {policy_id} is still being made after {wait_s:g} s",
                    status=202,
                    detail=resp.json().get("detail"),
                    response=resp,
                )
            self._sleep(delay)
        if to is not None:
            Path(to).write_bytes(resp.content)
        return resp.content

    def act(
        self,
        policy_id: str,
        observations: Any = None,
        *,
        state: Mapping[str, Any] | None = None,
        hidden: Any = None,
        values: bool = False,
        wait_s: float = 120.0,
    ) -> dict[str, Any]:
        """Greedy actions of the policy, run by the server (onnxruntime), for

        - `observations`: one PettingZoo observation dict ({"agent_0": {"grid", "vec", "adj"}, ...},
          as sim.pettingzoo_env gives it; numpy arrays are fine) or a list of them, one per
          environment; or
        - `state`: world states {"positions": (B, n, 2), "landmarks": (B, m, 2), "obstacles",
          "t", "last_actions"}, observed on the server with the policy's scenario.

        Answers {"actions": (B, n), ...}; `values=True` adds "values" (Q-values or logits, see
        "values_kind"). r_maddpg answers "hidden": pass it back as `hidden` on the next step.
        While an older policy's ONNX file is being made (409 with Retry-After) the call waits
        for it up to `wait_s` seconds."""
        if isinstance(observations, Mapping):
            observations = [observations]
        body: dict[str, Any] = {"return_values": values}
        for name, value in (("observations", observations), ("state", state), ("hidden", hidden)):
            if value is not None:
                body[name] = _jsonable(value)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                return self._json(
                    "POST", f"/v1/policies/{policy_id}/act", json=body, retry_transport=True
                )
            except Conflict as exc:  # the ONNX file is being made: it says when to come back
                delay = exc.retry_after
                if delay is None or time.monotonic() + delay > deadline:
                    raise
                self._sleep(delay)

    def episode(self, policy_id: str, to: str | Path | None = None) -> bytes:
        """One recorded validation episode (cogrl-episode/1 .npz; sim.episode.load_episode)."""
        return self._bytes(f"/v1/policies/{policy_id}/episode", None, to, _DEFAULT)

    # --- self-learning -------------------------------------------------------------------------

    def start_cycle(
        self,
        body: Mapping[str, Any] | None = None,
        *,
        env_steps: int | None = None,
        restarts: int | None = None,
        cases: int | None = None,
        case_ids: list[str] | None = None,
        **fields: Any,
    ) -> dict[str, Any]:
        """Start a self-learning cycle now (admin; Conflict while one runs). `env_steps` is the
        whole cycle's budget; other CycleIn fields (candidate_env_steps, ...) as keywords."""
        payload = _body(
            body, env_steps=env_steps, restarts=restarts, cases=cases, case_ids=case_ids, **fields
        )
        return self._json("POST", "/v1/self-learning/runs", json=payload or None)

    def list_cycles(self, limit: int = 20, offset: int = 0, cursor: str | None = None) -> Page:
        return self._json(
            "GET",
            "/v1/self-learning/runs",
            params={"limit": limit, "offset": offset, "cursor": cursor},
            retry_transport=True,
        )

    def get_cycle(self, cycle_id: str) -> dict[str, Any]:
        """What the cycle sampled, tried (each candidate's job and outcome), kept and why."""
        return self._json("GET", f"/v1/self-learning/runs/{cycle_id}", retry_transport=True)

    def cancel_cycle(self, cycle_id: str) -> dict[str, Any]:
        return self._json("POST", f"/v1/self-learning/runs/{cycle_id}/cancel", retry_transport=True)

    def wait_cycle(
        self,
        cycle_id: str,
        *,
        timeout: float | None = None,
        poll_s: float = 2.0,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Poll until the cycle is no longer running; as `wait`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            state = self.get_cycle(cycle_id)
            if progress is not None:
                progress(state)
            if state["status"] != "running":
                return state
            if deadline is not None and time.monotonic() + poll_s > deadline:
                raise WaitTimeout(f"cycle {cycle_id} still running after {timeout:g} s", state)
            self._sleep(poll_s)

    # --- the service ---------------------------------------------------------------------------

    def healthz(self) -> dict[str, Any]:
        return self._json("GET", "/healthz", retry_transport=True)

    def readyz(self) -> dict[str, Any]:
        """Database and broker reachable (503, retried, then Unavailable, when not)."""
        return self._json("GET", "/readyz", retry_transport=True)
