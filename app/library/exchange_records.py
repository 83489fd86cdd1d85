"""The records of a `cogrl-library/1` file (app.library.exchange), and the checks a line gets
before anything of it is written: the same an API request gets for what it stores."""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from app.errors import Invalid
from app.library.control import parse_choice
from app.library.scoring import SCORE_MAX
from app.policies import service as policy_access
from sim.spec import ScenarioSpec, SpecError


class LibraryFileError(ValueError):
    """A line of an export that cannot be imported; the message names the line, the case and the field."""


class Record(BaseModel):
    # An export is data from another deployment, checked as strictly as a request: no NaN, no
    # bool for a count, no field of another type. Fields a later format adds are ignored.
    model_config = ConfigDict(strict=True, allow_inf_nan=False, extra="ignore")


# No restart reaches SCORE_MAX (an episode takes a step at least), so a mean's rounding cannot either.
ScoreValue = Annotated[float, Field(ge=0.0, le=SCORE_MAX)]
Count = Annotated[int, Field(ge=1, le=2**31 - 1)]  # an INTEGER column
AlgorithmName = Annotated[str, Field(min_length=1, max_length=32)]


class SpecRecord(Record):
    body: dict[str, Any]


class ConfigurationRecord(Record):
    """What a case and each of its results have alike: a configuration and how it scored (the
    part checked_line validates as a job's body is validated)."""

    id: str | None = None
    algorithm: AlgorithmName
    hyperparameters: dict[str, Any]
    score: ScoreValue
    score_std: ScoreValue
    restarts: Count
    metrics: dict[str, Any]
    created_at: datetime | None = None


class CaseRecord(ConfigurationRecord):
    origin: str | None = None
    status: Literal["active", "quarantined"] = "active"
    best_result_id: str | None = None
    improved_at: datetime | None = None


class ResultRecord(ConfigurationRecord):
    job_id: str | None = None
    budget_env_steps: Count
    outcome: Literal["first", "replaced", "kept_incumbent", "retested", "imported"]
    reason: str
    provenance: dict[str, Any] | None = None


class EventRecord(Record):
    action: Literal["quarantine", "restore", "import"]
    actor: str = Field(max_length=64)
    reason: str
    created_at: datetime | None = None


# safetensors refuses headers over 100 MB; a policy file stays under 512 MiB (docs/guide.md).
MAX_POLICY_BYTES = 512 * 2**20


class PolicyFileRecord(Record):
    id: str = Field(min_length=1, max_length=64)
    name: str
    version: int | None = None
    tags: list[str] = Field([], max_length=policy_access.TAGS_MAX)
    job_id: str | None = None
    algorithm: AlgorithmName
    hyperparameters: dict[str, Any]
    metrics: dict[str, Any]
    observation: Annotated[int, Field(ge=1, le=2**31 - 1)]
    published: bool = False
    created_at: datetime | None = None
    size: Annotated[int, Field(ge=1, le=MAX_POLICY_BYTES)]
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    weights: str
    _content: bytes = PrivateAttr(b"")  # the decoded file, once checked

    def title(self) -> str:
        version = f" v{self.version}" if self.version is not None else ""
        return f"policy {self.id} ({self.name}{version})"


class CaseLine(Record):
    spec: SpecRecord
    case: CaseRecord
    results: list[ResultRecord] = []
    events: list[EventRecord] = []
    policy: PolicyFileRecord | None = None


def _file_algorithm(blob: bytes) -> str | None:
    """The algorithm a safetensors policy file's header names (learn.files writes it), read
    without torch; None when the bytes are not such a file."""
    size = int.from_bytes(blob[:8], "little") if len(blob) > 8 else 0
    if not 2 <= size <= len(blob) - 8:
        return None
    try:
        meta = json.loads(blob[8 : 8 + size]).get("__metadata__")
    except (ValueError, AttributeError):
        return None
    algorithm = meta.get("algorithm") if isinstance(meta, dict) else None
    return algorithm if isinstance(algorithm, str) else None


def _checked_policy(p: PolicyFileRecord) -> None:
    """The policy's file decoded (kept as `_content`, the base64 dropped) and checked against its
    sha256 and size, its name and tags by the registry's rules; LibraryFileError naming the field
    (and, for the file, the policy)."""
    for where, problem in [
        ("policy.name", policy_access.name_problem(p.name)),
        *[(f"policy.tags.{i}", policy_access.tag_problem(t)) for i, t in enumerate(p.tags)],
    ]:
        if problem is not None:
            raise LibraryFileError(f"{where}: {problem}")
    try:
        p.hyperparameters = parse_choice(p.algorithm, p.hyperparameters)
    except Invalid as exc:
        first = exc.errors()[0]
        field = ".".join(str(part) for part in first["loc"])
        raise LibraryFileError(f"policy.{field}: {first['msg']}") from exc
    if bad := _nonfinite(p.metrics, "policy.metrics"):
        raise LibraryFileError(f"{bad}: not a finite number")
    try:
        content = base64.b64decode(p.weights, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise LibraryFileError(f"policy.weights: {p.title()}: not base64 ({exc})") from exc
    digest = hashlib.sha256(content).hexdigest()
    if digest != p.sha256 or len(content) != p.size:
        raise LibraryFileError(
            f"policy.sha256: {p.title()}: its weights ({len(content)} bytes) hash to {digest}, "
            f"the file says {p.sha256} ({p.size} bytes): refused"
        )
    if _file_algorithm(content) != p.algorithm:
        raise LibraryFileError(
            f"policy.weights: {p.title()}: not a safetensors policy file of {p.algorithm}"
        )
    p._content, p.weights = content, ""


def _nonfinite(value: Any, path: str) -> str | None:
    """The path of the first NaN or infinity in a JSON value (metrics hold nested numbers)."""
    if isinstance(value, float) and not math.isfinite(value):
        return path
    items = (
        value.items()
        if isinstance(value, dict)
        else enumerate(value)
        if isinstance(value, list)
        else ()
    )
    return next((p for k, v in items if (p := _nonfinite(v, f"{path}.{k}"))), None)


def checked_line(line: str) -> tuple[ScenarioSpec, CaseLine]:
    """One case line, validated as the API validates what it stores; LibraryFileError's text is
    'field: what is wrong' (the caller adds the line and the case)."""
    try:
        rec = CaseLine.model_validate_json(line)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "record"
        raise LibraryFileError(f"{where}: {e['msg']}") from exc
    try:
        spec = ScenarioSpec.from_dict(rec.spec.body)
    except SpecError as exc:
        raise LibraryFileError(f"spec.body.{exc.field}: {exc.message}") from exc
    configurations: list[tuple[str, ConfigurationRecord]] = [("case", rec.case)]
    configurations += [(f"results.{i}", r) for i, r in enumerate(rec.results)]
    for where, c in configurations:
        try:
            # The check a job's body gets (POST /v1/jobs): a known algorithm, and hyperparameters
            # its model accepts, each within its bounds. The full set is stored, defaults filled in.
            c.hyperparameters = parse_choice(c.algorithm, c.hyperparameters)
        except Invalid as exc:
            first = exc.errors()[0]
            field = ".".join(str(p) for p in first["loc"])
            raise LibraryFileError(f"{where}.{field}: {first['msg']}") from exc
        if bad := _nonfinite(c.metrics, f"{where}.metrics"):
            raise LibraryFileError(f"{bad}: not a finite number")
    if rec.policy is not None:
        _checked_policy(rec.policy)
    return spec, rec
