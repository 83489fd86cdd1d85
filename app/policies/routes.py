"""Trained policies and their weights, and the registry: names, versions, tags and aliases."""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Header, HTTPException, Query, Response, status
from fastapi.responses import JSONResponse
from pydantic import AfterValidator, BaseModel, Field, WithJsonSchema
from sqlalchemy.orm import Session

from app import queue
from app.artifacts.service import ArtifactKind, artifact_bytes, newest_run_artifact
from app.auth.service import Admin, Principal, Reader, Submitter
from app.db import in_thread
from app.deps import Cursor, Limit, Offset, SessionDep
from app.downloads import RANGE_RESPONSES, download
from app.errors import Conflict, NotFound
from app.http_errors import (
    AUTH_RESPONSES,
    BODY_RESPONSES,
    NOT_FOUND,
    QUERY_RESPONSES,
    Pending,
    Problem,
)
from app.models import Artifact, Job, PolicyRecord
from app.pagination import Page
from app.policies import inference
from app.policies import queries as registry
from app.policies import service as policy_access
from app.policies.service import find_policy_for, find_serving_for
from app.routing import JsonRoute
from app.validation import Strict
from sim.observation import version_mismatch

router = APIRouter(
    prefix="/v1/policies",
    tags=["policies"],
    responses={**AUTH_RESPONSES, **NOT_FOUND},
    route_class=JsonRoute,
)
# Downloads stream from the artifact store and answer byte ranges (app/downloads.py).
RangeHeader = Annotated[
    str | None,
    Header(alias="Range", description="`bytes=a-b` (or `a-`, `-n`): only those bytes, 206"),
]
IfRangeHeader = Annotated[
    str | None,
    Header(alias="If-Range", description="the ETag: the range only while the file is that one"),
]


class PolicyOut(BaseModel):
    id: str
    name: str = Field(description="the policy's name; by default its scenario's (formation-5)")
    version: int = Field(description="counts up per name: 1, 2, ... in the order policies got it")
    tags: list[str] = Field(description="alphabetical; set with PATCH")
    job_id: str
    run_id: str
    spec_id: str
    case_id: str | None = Field(description="the case its job filed a result into, if any")
    aliases: list[str] = Field(
        description="`champion` while it is its case's incumbent (derived, never stored)"
    )
    algorithm: str
    hyperparameters: dict[str, Any]
    metrics: dict[str, Any] = Field(
        description="its validation scores: success_rate, mean_steps, mean_reward, ..."
    )
    created_at: datetime
    # Published: every key may read these weights and start from them (docs/decisions.md, "Weights stay with their owner").
    published: bool
    published_at: datetime | None
    checkpoint_url: str
    episode_url: str
    trajectory_urls: dict[str, str]
    attention_url: str
    export_urls: dict[str, str]
    act_url: str


def _word(check: Callable[[str], str | None]) -> AfterValidator:
    """A pydantic validator from a rule of app.policies.service (which says what is wrong)."""

    def validate(value: str) -> str:
        problem = check(value)
        if problem is not None:
            raise ValueError(problem)
        return value

    return AfterValidator(validate)


def _word_schema(most: int) -> WithJsonSchema:
    # The rule as JSON Schema states it, for clients and schemathesis; the check itself is the
    # service's, whose message says what is wrong.
    return WithJsonSchema(
        {"type": "string", "minLength": 1, "maxLength": most, "pattern": policy_access.WORD_PATTERN}
    )


PolicyName = Annotated[str, _word(policy_access.name_problem), _word_schema(policy_access.NAME_MAX)]
Tag = Annotated[str, _word(policy_access.tag_problem), _word_schema(policy_access.TAG_MAX)]


class PolicyPatch(Strict):
    """What PATCH changes; a field left out stays as it is."""

    name: PolicyName | None = Field(
        None,
        description=f"1 to {policy_access.NAME_MAX} characters: {policy_access.WORD_RULE}; "
        "a new name gives the next version under it",
    )
    tags: list[Tag] | None = Field(
        None,
        max_length=policy_access.TAGS_MAX,
        description=f"the policy's tags, all of them (at most {policy_access.TAGS_MAX}, each 1 "
        f"to {policy_access.TAG_MAX} characters of the same rule); repeats fold",
    )


def _policy(session: SessionDep, policy_id: str, principal: Principal) -> PolicyRecord:
    """The policy, if this caller may see its job or it is published; another key's unpublished
    one is as absent as a missing one."""
    policy = find_policy_for(session, principal, policy_id)
    if policy is None:
        raise NotFound("policy", policy_id[:64])
    return policy


_ID = r"^[0-9a-f]{1,32}$"


@router.get(
    "", response_model=Page[PolicyOut], operation_id="list_policies", responses=QUERY_RESPONSES
)
def list_policies(
    session: SessionDep,
    principal: Reader,
    limit: Limit = 50,
    offset: Offset = 0,
    cursor: Cursor = None,
    algorithm: Annotated[str | None, Query(max_length=32, pattern=r"^[A-Za-z0-9_-]+$")] = None,
    name: Annotated[
        str | None, Query(max_length=policy_access.NAME_MAX, pattern=policy_access.WORD_PATTERN)
    ] = None,
    tag: Annotated[
        str | None, Query(max_length=policy_access.TAG_MAX, pattern=policy_access.WORD_PATTERN)
    ] = None,
    case: Annotated[
        str | None, Query(pattern=_ID, description="policies whose job filed into this case")
    ] = None,
    job: Annotated[str | None, Query(pattern=_ID, description="this job's policies")] = None,
    alias: Annotated[
        registry.Alias | None, Query(description="champion: every active case's incumbent")
    ] = None,
) -> Page[PolicyOut]:
    """The policies this key may see (its own and published ones; an admin: all), newest first."""
    filters = registry.PolicyFilter(algorithm, name, tag, case, job, alias)
    page = registry.list_policies(session, principal, filters, limit, offset, cursor)
    standing = registry.standings(session, page.items)
    items = [PolicyOut.model_validate(_out(p, standing[p.id])) for p in page.items]
    return Page[PolicyOut].of(page, items, limit, offset)


@router.get("/{policy_id}", response_model=PolicyOut, operation_id="get_policy")
async def get_policy(policy_id: str, session: SessionDep, principal: Reader) -> dict:
    """A trained policy: its name and version, job, case, algorithm, hyperparameters and
    validation metrics."""
    return await in_thread(session, lambda s: _answer(s, _policy(s, policy_id, principal)))


@router.patch(
    "/{policy_id}", response_model=PolicyOut, operation_id="update_policy", responses=BODY_RESPONSES
)
def update_policy(
    policy_id: str, body: PolicyPatch, session: SessionDep, principal: Submitter
) -> dict:
    """Rename or tag a policy (its owner, or an admin). A new name gives it the next version under
    that name; `tags` replaces all of them. Another key's unpublished policy is 404; a published
    one it may read but not change is 403."""
    p = _policy(session, policy_id, principal)
    job = session.get(Job, p.job_id)
    if not policy_access.may_change(job.owner if job is not None else None, principal):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"policy {p.id} is another key's (published, so readable): only its owner or an "
            "admin may rename or tag it",
        )
    if body.name is not None:
        policy_access.rename(p, body.name)
    if body.tags is not None:
        policy_access.set_tags(p, body.tags)
    session.commit()
    return _answer(session, p)


@router.post("/{policy_id}/publish", response_model=PolicyOut, operation_id="publish_policy")
def publish_policy(policy_id: str, session: SessionDep, principal: Admin) -> dict:
    """Share a policy with every key (admin): any may then read, download, export and act with
    it, and start jobs from it, `auto` included. Publishing again changes nothing."""
    p = policy_access.publish(_policy(session, policy_id, principal), principal.key_id or "local")
    session.commit()
    return _answer(session, p)


@router.post("/{policy_id}/unpublish", response_model=PolicyOut, operation_id="unpublish_policy")
def unpublish_policy(policy_id: str, session: SessionDep, principal: Admin) -> dict:
    """Make a policy its owner's again (admin): no new job of another key starts from it; copies
    made while it was published (downloads, jobs started from it) are not called back."""
    p = policy_access.withdraw(_policy(session, policy_id, principal))
    session.commit()
    return _answer(session, p)


def _answer(session: SessionDep, p: PolicyRecord) -> dict[str, Any]:
    return _out(p, registry.standings(session, [p])[p.id])


def _out(p: PolicyRecord, standing: registry.Standing) -> dict[str, Any]:
    return {
        "id": p.id,
        "name": p.name,
        "version": p.version,
        "tags": p.tags,
        "job_id": p.job_id,
        "run_id": p.run_id,
        "spec_id": p.spec_id,
        "case_id": standing.case_id,
        "aliases": standing.aliases,
        "algorithm": p.algorithm,
        "hyperparameters": p.hyperparameters,
        "metrics": p.metrics,
        "created_at": p.created_at,
        "published": p.published_at is not None,
        "published_at": p.published_at,
        "checkpoint_url": f"/v1/policies/{p.id}/checkpoint",
        "episode_url": f"/v1/policies/{p.id}/episode",
        "trajectory_urls": {fmt: f"/v1/policies/{p.id}/trajectory.{fmt}" for fmt in ("png", "svg")},
        "attention_url": f"/v1/policies/{p.id}/attention",
        "export_urls": {fmt: f"/v1/policies/{p.id}/export?format={fmt}" for fmt in EXPORT_EXT},
        "act_url": f"/v1/policies/{p.id}/act",
    }


@router.get(
    "/{policy_id}/checkpoint",
    operation_id="download_policy_checkpoint",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}, **RANGE_RESPONSES},
)
def download_checkpoint(
    policy_id: str,
    session: SessionDep,
    principal: Reader,
    byte_range: RangeHeader = None,
    if_range: IfRangeHeader = None,
) -> Response:
    """The trained weights: safetensors, with what the network is in its metadata (docs/guide.md).

    Artifacts are rows that name objects in the store by keys the service made: an id names a
    row or nothing, so no download can reach outside the store."""
    art = session.get(Artifact, _policy(session, policy_id, principal).artifact_id)
    if art is None:
        raise NotFound("checkpoint of policy", policy_id[:64])
    return download(art, disposition="attachment", byte_range=byte_range, if_range=if_range)


def _run_artifact(
    session: SessionDep,
    policy_id: str,
    principal: Principal,
    kind: ArtifactKind,
    media_type: str | None,
    what: str,
    byte_range: str | None,
    if_range: str | None,
) -> Response:
    """The newest artifact of this kind that the policy's run stored."""
    art = newest_run_artifact(
        session, _policy(session, policy_id, principal).run_id, kind, media_type
    )
    if art is None:
        raise NotFound(what, policy_id[:64])
    return download(art, disposition="inline", byte_range=byte_range, if_range=if_range)


@router.get(
    "/{policy_id}/episode",
    operation_id="download_policy_episode",
    response_class=Response,
    responses={200: {"content": {"application/x-npz": {}}}, **RANGE_RESPONSES},
)
def download_episode(
    policy_id: str,
    session: SessionDep,
    principal: Reader,
    byte_range: RangeHeader = None,
    if_range: IfRangeHeader = None,
) -> Response:
    """One recorded validation episode (cogrl-episode/1 .npz; load with sim.episode.load_episode)."""
    return _run_artifact(
        session,
        policy_id,
        principal,
        ArtifactKind.EPISODE,
        None,
        "recorded episode of policy",
        byte_range,
        if_range,
    )


@router.get(
    "/{policy_id}/trajectory.png",
    operation_id="get_policy_trajectory_png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, **RANGE_RESPONSES},
)
def trajectory_png(
    policy_id: str,
    session: SessionDep,
    principal: Reader,
    byte_range: RangeHeader = None,
    if_range: IfRangeHeader = None,
) -> Response:
    """The recorded episode's trajectory picture (paths, rings, slots, landmarks, obstacles)."""
    return _run_artifact(
        session,
        policy_id,
        principal,
        ArtifactKind.PICTURE,
        "image/png",
        "trajectory picture of policy",
        byte_range,
        if_range,
    )


@router.get(
    "/{policy_id}/trajectory.svg",
    operation_id="get_policy_trajectory_svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}}, **RANGE_RESPONSES},
)
def trajectory_svg(
    policy_id: str,
    session: SessionDep,
    principal: Reader,
    byte_range: RangeHeader = None,
    if_range: IfRangeHeader = None,
) -> Response:
    """The same picture as SVG."""
    return _run_artifact(
        session,
        policy_id,
        principal,
        ArtifactKind.PICTURE,
        "image/svg+xml",
        "trajectory picture of policy",
        byte_range,
        if_range,
    )


@router.get(
    "/{policy_id}/attention",
    operation_id="get_policy_attention",
    response_class=Response,
    responses={200: {"content": {"application/json": {}}}, **RANGE_RESPONSES},
)
def attention(
    policy_id: str,
    session: SessionDep,
    principal: Reader,
    byte_range: RangeHeader = None,
    if_range: IfRangeHeader = None,
) -> Response:
    """CBAM's spatial attention over agent 0's egocentric grid at a few steps of a test episode
    (`cogrl-attention/1`: per step the (G, G) map in [0, 1] and the grid's channels); 404 when the
    policy has none (use_cbam off, or an algorithm without CBAM)."""
    return _run_artifact(
        session,
        policy_id,
        principal,
        ArtifactKind.ATTENTION,
        None,
        "attention maps of policy",
        byte_range,
        if_range,
    )


# --- export and act ----------------------------------------------------------------------------

EXPORT_EXT = {"onnx": "onnx", "torchscript": "torchscript.pt"}
RETRY_AFTER_S = 2
_EXPORT_RESPONSES: dict[int | str, dict[str, Any]] = {
    422: {"model": Problem, "description": "this policy cannot be exported; `detail` says why"},
}


def _refusal(session: SessionDep, policy: PolicyRecord) -> HTTPException | None:
    """The 422 of a policy this exporter could not export, if it tried (an older one's failure
    is retried: the route answers as for a policy not yet exported)."""
    art = newest_run_artifact(session, policy.run_id, ArtifactKind.EXPORT_ERROR)
    reason = None if art is None else inference.export_error_reason(artifact_bytes(art))
    if reason is None:
        return None
    return HTTPException(
        status.HTTP_422_UNPROCESSABLE_CONTENT, f"policy {policy.id} cannot be exported: {reason}"
    )


def _pending(policy: PolicyRecord, what: str) -> str:
    queue.request_export(policy.id)
    return (
        f"policy {policy.id} was made before exports existed; a worker is writing its {what} now. "
        f"Retry in {RETRY_AFTER_S} s"
    )


@router.get(
    "/{policy_id}/export",
    operation_id="export_policy",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the model file"},
        202: {
            "model": Pending,
            "description": "the file is being made (older policy); see Retry-After",
        },
        **_EXPORT_RESPONSES,
        **BODY_RESPONSES,
        **RANGE_RESPONSES,
    },
)
def export(
    policy_id: str,
    session: SessionDep,
    principal: Reader,
    format: inference.Format = Query(
        "onnx", description="onnx (onnxruntime, any language) or torchscript (torch.jit.load)"
    ),
    byte_range: RangeHeader = None,
    if_range: IfRangeHeader = None,
) -> Response:
    """The policy as a model file: (grid, vec, adj) -> per-agent Q-values or logits, batch (and, where
    the policy allows, agent) axes dynamic; the metadata carries the observation spec, algorithm,
    hyperparameters and spec hash (worker/export.py). A policy made before exports existed answers
    202 with Retry-After while a worker converts it; one that cannot be exported, 422 saying why."""
    p = _policy(session, policy_id, principal)
    art = newest_run_artifact(session, p.run_id, ArtifactKind(format))
    if art is not None:
        return download(
            art,
            disposition="attachment",
            filename=f"policy-{p.id}.{EXPORT_EXT[format]}",
            byte_range=byte_range,
            if_range=if_range,
        )
    refusal = _refusal(session, p)
    if refusal is not None:
        raise refusal
    return JSONResponse(
        {"detail": _pending(p, f"{format} file")},
        status_code=status.HTTP_202_ACCEPTED,
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )


@router.post(
    "/{policy_id}/act",
    response_model=inference.ActOut,
    response_model_exclude_unset=True,
    operation_id="act_policy",
    responses={
        409: {
            "model": Problem,
            "description": "the ONNX file is being made (older policy); see Retry-After",
        },
        **_EXPORT_RESPONSES,
        **BODY_RESPONSES,
    },
)
async def act(
    policy_id: str, body: inference.ActIn, session: SessionDep, principal: Reader
) -> dict[str, Any]:
    """Greedy actions of the policy for a batch of observations (the PettingZoo adapter's layout)
    or world states (the server observes them with the policy's scenario), run by onnxruntime on
    the policy's ONNX file; `return_values` adds the model's per-action values. r_maddpg returns
    its GRU state as `hidden`, to pass back with the next step."""

    # Async, its reads, the model's run and the commit in one thread hop (app.db.in_thread); the
    # model releases the GIL while it runs, so the event loop goes on serving.
    def work(session: Session) -> dict[str, Any]:
        served = find_serving_for(session, principal, policy_id)
        if served is None:
            raise NotFound("policy", policy_id[:64])
        stale = version_mismatch(served.observation)
        if stale is not None:
            raise Conflict(f"policy {served.id}: {stale}")
        onnx_id = served.onnx_id
        if onnx_id is None:
            p = _policy(session, policy_id, principal)
            refusal = _refusal(session, p)
            if refusal is not None:
                raise refusal
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                _pending(p, "ONNX file"),
                headers={"Retry-After": str(RETRY_AFTER_S)},
            )

        def content() -> bytes:
            artifact = session.get(Artifact, onnx_id)
            assert artifact is not None  # its id was selected just above
            return artifact_bytes(artifact)

        model = inference.cache().get(onnx_id, content)
        trained_on = json.loads(model.meta["trained_on"])
        return {"policy_id": served.id, **inference.act(model, body, trained_on)}

    return await in_thread(session, work)
