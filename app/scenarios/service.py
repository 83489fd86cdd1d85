"""Perceive: turn a request into a validated ScenarioSpec and store it once in the data base D."""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import fields
from typing import Any

from sqlalchemy import bindparam, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, make_transient_to_detached

from app.errors import InvalidField
from app.models import Spec
from app.scenarios.schemas import ScenarioIn, TaskIn
from app.ttl import TtlCache
from sim import layout
from sim.spec import PRESETS, ScenarioSpec, SpecError

_TASK_FIELDS = set(TaskIn.model_fields)


def canonical(spec: ScenarioSpec) -> dict[str, Any]:
    """Field values with their declared types, so 3 and 3.0 hash alike."""
    out: dict[str, Any] = {}
    for f in fields(spec):
        v = getattr(spec, f.name)
        if isinstance(v, float) or f.type in ("float", float):
            v = round(float(v), 9)
        out[f.name] = v
    return out


def spec_hash(spec: ScenarioSpec) -> str:
    return hashlib.sha256(
        json.dumps(canonical(spec), sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()


def merged(body: ScenarioIn) -> dict[str, Any]:
    """The ScenarioSpec arguments a request describes: its preset's first, then the fields given."""
    args: dict[str, Any] = dict(PRESETS[body.preset]) if body.preset else {}
    for part in (body.task, body.environment):
        if part is not None:
            args.update({k: v for k, v in part.model_dump().items() if v is not None})
    return args


def build(body: ScenarioIn) -> ScenarioSpec:
    """The scenario a request describes (perceive); a broken rule becomes a 422 naming the field."""
    try:
        spec = ScenarioSpec.from_dict(merged(body))
        fault = _infeasible(spec)
        if fault is not None:
            raise SpecError(*fault)
    except SpecError as exc:
        part = (
            ("task",)
            if exc.field in _TASK_FIELDS
            else (() if exc.field == "preset" else ("environment",))
        )
        raise InvalidField((*part, exc.field), exc.message) from exc
    return spec


_BY_HASH = select(Spec).where(Spec.hash == bindparam("hash"))  # built once: every request runs it


@functools.lru_cache(maxsize=4096)
def _infeasible(spec: ScenarioSpec) -> tuple[str, str] | None:
    """check_feasible's verdict (field and message), kept per scenario: a function of the spec
    alone that places its obstacles, up to 6 ms of a request (formation-15), and users ask for
    the same scenarios again and again."""
    try:
        layout.check_feasible(spec)
    except SpecError as exc:
        return exc.field, exc.message
    return None


# Spec rows never change and are never deleted: a row this process read by its hash stays that
# row, so its columns are kept and the next request for the scenario skips its SELECT. Only
# rows read, never rows this session inserted (its transaction may yet roll back); believed for
# KNOWN_S, which bounds what a database reset under a running process could cost.
KNOWN = TtlCache[tuple[str, str], dict[str, Any]](size=4096)
KNOWN_S = 600.0
_INSERTED = "cogrl.specs_inserted"  # session.info: ids of the spec rows this session added


def store(session: Session, spec: ScenarioSpec) -> Spec:
    """The spec's row, created on first sight (deduplicated by its canonical hash)."""
    digest = spec_hash(spec)
    key = (str(session.get_bind().engine.url), digest)
    known = KNOWN.get(key, KNOWN_S)
    if known is not None:
        row = Spec(**known)
        make_transient_to_detached(row)  # as if loaded: no INSERT, no SELECT
        return session.merge(row, load=False)
    found = session.scalar(_BY_HASH, {"hash": digest})
    if found is not None:
        if found.id not in session.info.get(_INSERTED, ()):
            KNOWN.put(key, {c: getattr(found, c) for c in _COLUMNS})
        return found
    # Two requests for one new scenario race here (two retries with one Idempotency-Key, or two
    # users). On PostgreSQL the second insert waits for the first to commit, then violates the
    # unique hash: its savepoint rolls back, and the row the winner committed is the one to use.
    try:
        with session.begin_nested():
            row = Spec(hash=digest, kind=spec.kind, body=canonical(spec))
            session.add(row)
    except IntegrityError:
        won = session.scalar(_BY_HASH, {"hash": digest})
        # None: the winner rolled back after all, and there is nothing to race with now.
        return won if won is not None else store(session, spec)
    session.info.setdefault(_INSERTED, set()).add(row.id)
    return row


_COLUMNS = ("id", "hash", "kind", "body", "created_at")


def load(row: Spec) -> ScenarioSpec:
    return ScenarioSpec.from_dict(row.body)
